//! Voxel keys and an open-addressing index from a voxel to a dense index,
//! for the model's and the scene's grids.

pub(crate) const KEY_BITS: u32 = 21;
const KEY_OFFSET: i64 = 1 << (KEY_BITS - 1);
const KEY_MASK: u64 = (1 << KEY_BITS) - 1;

/// Packs integer voxel coordinates into one key; `None` beyond ±2²⁰ cells.
#[inline]
pub(crate) fn voxel_key(c: [i32; 3]) -> Option<u64> {
    let mut key = 0u64;
    for (axis, &v) in c.iter().enumerate() {
        let shifted = v as i64 + KEY_OFFSET;
        if !(0..(1 << KEY_BITS)).contains(&shifted) {
            return None;
        }
        key |= (shifted as u64 & KEY_MASK) << (KEY_BITS * (2 - axis as u32));
    }
    Some(key)
}

/// Integer cell of a point for a grid of pitch `inv_step`⁻¹.
#[inline]
pub(crate) fn cell_of(p: &[f32; 3], inv_step: f32) -> [i32; 3] {
    [
        (p[0] * inv_step).floor() as i32,
        (p[1] * inv_step).floor() as i32,
        (p[2] * inv_step).floor() as i32,
    ]
}

/// Each point's voxel key on a grid of pitch `inv_step`⁻¹ with its index,
/// sorted: a voxel's points are consecutive, in index order. Points beyond
/// the keys' range are left out.
pub(crate) fn sorted_by_voxel(pts: &[[f32; 3]], inv_step: f32) -> Vec<(u64, u32)> {
    let mut keyed: Vec<(u64, u32)> = pts
        .iter()
        .enumerate()
        .filter_map(|(i, p)| voxel_key(cell_of(p, inv_step)).map(|k| (k, i as u32)))
        .collect();
    keyed.sort_unstable();
    keyed
}

/// An open-addressing map from a voxel key to a dense index (no deletion).
#[derive(Clone, Debug)]
pub(crate) struct KeyIndex {
    keys: Vec<u64>,
    vals: Vec<u32>,
    shift: u32,
}

const EMPTY: u64 = u64::MAX;

impl KeyIndex {
    pub(crate) fn with_capacity(n: usize) -> Self {
        let cap = (2 * n.max(8)).next_power_of_two();
        Self {
            keys: vec![EMPTY; cap],
            vals: vec![0; cap],
            shift: 64 - cap.trailing_zeros(),
        }
    }

    #[inline]
    fn slot(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize
    }

    /// Inserts or overwrites.
    pub(crate) fn insert(&mut self, key: u64, val: u32) {
        let mask = self.keys.len() - 1;
        let mut i = self.slot(key);
        loop {
            if self.keys[i] == EMPTY || self.keys[i] == key {
                self.keys[i] = key;
                self.vals[i] = val;
                return;
            }
            i = (i + 1) & mask;
        }
    }

    #[inline]
    pub(crate) fn get(&self, key: u64) -> Option<u32> {
        let mask = self.keys.len() - 1;
        let mut i = self.slot(key);
        loop {
            let k = self.keys[i];
            if k == key {
                return Some(self.vals[i]);
            }
            if k == EMPTY {
                return None;
            }
            i = (i + 1) & mask;
        }
    }

    #[inline]
    pub(crate) fn get_cell(&self, c: [i32; 3]) -> Option<u32> {
        voxel_key(c).and_then(|k| self.get(k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_index_round_trip() {
        let mut idx = KeyIndex::with_capacity(100);
        for i in 0..100i32 {
            idx.insert(voxel_key([i, -i, 3 * i]).unwrap(), i as u32);
        }
        for i in 0..100i32 {
            assert_eq!(idx.get_cell([i, -i, 3 * i]), Some(i as u32));
        }
        assert_eq!(idx.get_cell([1, 1, 1]), None);
    }
}
