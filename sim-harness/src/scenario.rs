//! The cells the harness can simulate: the paper's belt-to-fixture task and
//! four more, each exercising another constraint kind (paper III).
//!
//! Every scenario fills the cell's fixture ([`CellLayout::fixture`], 3 × 4
//! slots) from a source of parts; they differ in the source.

use std::fmt;

use nalgebra::{Isometry3, Point3, Vector3};
use rand::Rng;

use crate::cell::{
    CellLayout, Fixture, GroundTruth, PARTS_PER_REFILL, add_fixture, scatter_poses, upright,
};
use crate::rotorcap::FLANGE_RADIUS;
use crate::scene::{ObjectId, ObjectKind, Scene};

/// Where parts come from, chosen with `--scenario`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Scenario {
    /// The paper's task: 8 upright rotorcaps per refill in a row on a narrow
    /// belt, into the fixture. Learned: a belt and a fixture.
    Paper,
    /// A part feeder presents one rotorcap at a time at one feed point (±2 mm)
    /// as soon as the last one is taken. Learned: a point and a fixture.
    Feeder,
    /// 8 upright rotorcaps anywhere on a 0.30 m wide belt. Learned: a table
    /// and a fixture.
    WideBelt,
    /// 8 rotorcaps anywhere on the wide belt's floor, each upright or upside
    /// down (two stable poses). Learned: an unstructured table and a
    /// fixture.
    Bin,
    /// 12 rotorcaps in a source fixture, moved into the destination fixture.
    /// Learned: two fixtures.
    FixtureToFixture,
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Paper => "paper",
            Self::Feeder => "feeder",
            Self::WideBelt => "wide-belt",
            Self::Bin => "bin",
            Self::FixtureToFixture => "fixture-to-fixture",
        })
    }
}

/// When the source gets new parts.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum RefillPolicy {
    /// When a locate finds no part to pick (the paper's rule). Leftovers the
    /// vision missed are carried off first, so new parts never overlap them.
    WhenNoneFound,
    /// As soon as the source is empty, without a locate (a feeder has its
    /// own sensor).
    WhenEmpty,
}

/// A scenario's geometry and its source of parts.
#[derive(Clone, Debug)]
pub struct ScenarioCell {
    /// Which scenario.
    pub scenario: Scenario,
    /// The cell: table, belt, destination fixture.
    pub layout: CellLayout,
    /// The source fixture of [`Scenario::FixtureToFixture`].
    pub source_fixture: Option<Fixture>,
    /// The feed point of [`Scenario::Feeder`] (world, m).
    pub feed_point: Point3<f64>,
}

impl ScenarioCell {
    /// The cell of `scenario`.
    #[must_use]
    pub fn new(scenario: Scenario) -> Self {
        let layout = match scenario {
            Scenario::WideBelt | Scenario::Bin => CellLayout::wide_belt(),
            _ => CellLayout::paper(),
        };
        let b = layout.belt;
        let feed_point = b.top_centre + Vector3::new(0.5 * b.length - 0.12, 0.0, 0.0);
        let source_fixture =
            (scenario == Scenario::FixtureToFixture).then(|| layout.source_fixture());
        Self {
            scenario,
            layout,
            source_fixture,
            feed_point,
        }
    }

    /// When the source is refilled.
    #[must_use]
    pub fn refill_policy(&self) -> RefillPolicy {
        match self.scenario {
            Scenario::Feeder => RefillPolicy::WhenEmpty,
            _ => RefillPolicy::WhenNoneFound,
        }
    }

    /// The fixed geometry of the cell, without parts. The fixture-to-fixture
    /// cell has no belt; it has the source fixture instead.
    #[must_use]
    pub fn static_scene(&self) -> (Scene, GroundTruth) {
        let (mut scene, mut truth) = self.layout.static_scene();
        if let Some(source) = &self.source_fixture {
            for id in truth.belt.drain(..) {
                scene.remove(id);
            }
            truth
                .fixture
                .extend(add_fixture(&mut scene, source, "source "));
        }
        (scene, truth)
    }

    /// Whether a part at this pose is in the source, where the robot picks.
    #[must_use]
    pub fn is_in_source(&self, world_from_object: &Isometry3<f64>) -> bool {
        let p = Point3::from(world_from_object.translation.vector);
        match self.scenario {
            Scenario::Paper | Scenario::WideBelt => self.layout.is_on_belt(world_from_object),
            // Upside down, the origin is a part's height above the belt.
            Scenario::Bin => {
                let d = p - self.layout.belt.top_centre;
                d.x.abs() <= 0.5 * self.layout.belt.length
                    && d.y.abs() <= 0.5 * self.layout.belt.width
                    && d.z > -0.005
                    && d.z < crate::rotorcap::HEIGHT + 0.005
            }
            Scenario::Feeder => (p - self.feed_point).norm() < 0.02,
            Scenario::FixtureToFixture => self.source_fixture.is_some_and(|f| f.covers(&p)),
        }
    }

    /// New parts for the source, given the parts already there (the poses
    /// of the parts in the source). The belt kinds return a full refill and
    /// the caller removes the leftovers first; the feeder returns one part
    /// when its point is empty; the source fixture fills its empty slots.
    pub fn refill_poses(
        &self,
        present: &[Isometry3<f64>],
        rng: &mut impl Rng,
    ) -> Vec<Isometry3<f64>> {
        let b = self.layout.belt;
        let half = [0.5 * b.length - 0.02, 0.5 * b.width - 0.015];
        match self.scenario {
            Scenario::Paper => self.layout.belt_refill_poses(rng),
            Scenario::WideBelt => scatter_poses(rng, b.top_centre, half, PARTS_PER_REFILL, 0.0),
            Scenario::Bin => scatter_poses(rng, b.top_centre, half, PARTS_PER_REFILL, 0.5),
            Scenario::Feeder => {
                if present.is_empty() {
                    let jitter = Vector3::new(
                        rng.random_range(-0.002..=0.002),
                        rng.random_range(-0.002..=0.002),
                        0.0,
                    );
                    vec![upright(
                        self.feed_point + jitter,
                        rng.random_range(0.0..std::f64::consts::TAU),
                    )]
                } else {
                    Vec::new()
                }
            }
            Scenario::FixtureToFixture => {
                let Some(f) = &self.source_fixture else {
                    return Vec::new();
                };
                f.slot_centres()
                    .into_iter()
                    .filter(|c| {
                        present
                            .iter()
                            .all(|p| (p.translation.vector - c.coords).norm() > FLANGE_RADIUS)
                    })
                    .map(|c| upright(c, rng.random_range(0.0..std::f64::consts::TAU)))
                    .collect()
            }
        }
    }

    /// The blacklist radius a failed pick reports (m; 0: the service's
    /// default, 2 cm). A feeder presents every part at the same point and a
    /// source fixture holds them at fixed slots, so a 2 cm blacklist there
    /// would hide the next part at that place too (for the blacklist's 10
    /// minutes): 1 mm keeps only the wrong pose itself out.
    #[must_use]
    pub fn blacklist_radius(&self) -> f64 {
        match self.scenario {
            Scenario::Feeder | Scenario::FixtureToFixture => 0.001,
            _ => 0.0,
        }
    }

    /// Whether a refill replaces the leftovers (a belt advancing) rather
    /// than adding to them.
    #[must_use]
    pub fn refill_clears_leftovers(&self) -> bool {
        matches!(
            self.scenario,
            Scenario::Paper | Scenario::WideBelt | Scenario::Bin
        )
    }

    /// The objects of the scene that are parts in the source.
    #[must_use]
    pub fn source_parts(&self, scene: &Scene) -> Vec<(ObjectId, Isometry3<f64>)> {
        scene
            .objects()
            .iter()
            .filter(|o| o.kind == ObjectKind::Part && self.is_in_source(&o.world_from_object))
            .map(|o| (o.id, o.world_from_object))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{RenderOptions, render};
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    #[test]
    fn every_scenario_refills_into_its_source_and_the_camera_sees_the_parts() {
        for scenario in [
            Scenario::Paper,
            Scenario::Feeder,
            Scenario::WideBelt,
            Scenario::Bin,
            Scenario::FixtureToFixture,
        ] {
            let cell = ScenarioCell::new(scenario);
            let (mut scene, _) = cell.static_scene();
            let mut rng = Pcg64::seed_from_u64(3);
            let poses = cell.refill_poses(&[], &mut rng);
            let expected = match scenario {
                Scenario::Feeder => 1,
                Scenario::FixtureToFixture => 12,
                _ => PARTS_PER_REFILL,
            };
            assert_eq!(poses.len(), expected, "{scenario}");
            let ids: Vec<_> = poses
                .iter()
                .map(|p| {
                    assert!(cell.is_in_source(p), "{scenario}: {p:?}");
                    assert!(
                        !cell
                            .layout
                            .fixture
                            .covers(&Point3::from(p.translation.vector))
                    );
                    scene.add_part(*p)
                })
                .collect();
            assert_eq!(cell.source_parts(&scene).len(), expected);
            let frame = render(
                &scene,
                &cell.layout.camera_sized(320, 240),
                &RenderOptions::default(),
            );
            for id in ids {
                assert!(
                    frame.points_on(id) > 40,
                    "{scenario}: {id:?} {}",
                    frame.points_on(id)
                );
            }
            if scenario == Scenario::Bin {
                let flipped = poses
                    .iter()
                    .filter(|p| (p.rotation * Vector3::z()).z < 0.0)
                    .count();
                assert!(flipped > 0 && flipped < poses.len(), "{flipped}");
            }
        }
    }
}
