//! `ListEvents` filtered by a rare type on a large store: the first page of a
//! type that holds 100 events, in a store of 1 M events.
//!
//! `cargo bench -p locus-tests --bench event_index [-- EVENTS [RARE]]`
//! (defaults 1 000 000 and 100)
//!
//! Writes the store directly through `SledStore` (the RPC import is not what
//! is measured), spreading the rare type's events evenly over the id range so
//! an id-order scan has to walk all of it; then starts a server on it and
//! times `ListEvents(object_type = rare)` through the client.

use std::time::{Duration, Instant};

use locus_client::LocusClient;
use locus_server::events::{Action, ObjectType, PoseEvent, Timestamp, try_pose};
use locus_server::store::{SledStore, Store};

const RARE: &str = "rare-part";

fn event(object_type: &ObjectType, i: usize) -> PoseEvent {
    let x = -0.45 + 0.9 * ((i * 7919) % 1000) as f64 / 1000.0;
    PoseEvent {
        object_type: object_type.clone(),
        world_from_object: try_pose([x, 0.22, 0.81], [0.0, 0.0, 0.0, 1.0]).expect("pose"),
        action: if i.is_multiple_of(2) {
            Action::Pick
        } else {
            Action::Place
        },
        time: Timestamp(1_700_000_000_000_000_000 + i as i64 * 1_000_000),
        source: "bench".into(),
    }
}

fn main() {
    let args = locus_tests::bench_args();
    let events: usize = args
        .first()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let rare: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let every = (events / rare.max(1)).max(1);
    let dir = tempfile::tempdir().expect("temp dir");

    let started = Instant::now();
    {
        let store = SledStore::open(dir.path()).expect("store opens");
        let common = ObjectType::try_new("rotorcap").expect("type");
        let rare_type = ObjectType::try_new(RARE).expect("type");
        let mut batch = Vec::with_capacity(10_000);
        for i in 0..events {
            // The rare events sit in the middle of each stride.
            let ty = if i % every == every / 2 && i / every < rare {
                &rare_type
            } else {
                &common
            };
            batch.push(event(ty, i));
            if batch.len() == 10_000 {
                store.append(&batch).expect("append");
                batch.clear();
            }
        }
        store.append(&batch).expect("append");
        store.sync().expect("sync");
    }
    println!(
        "wrote {events} events ({rare} of {RARE:?}) in {:.1} s",
        started.elapsed().as_secs_f64()
    );

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    runtime.block_on(async {
        let started = Instant::now();
        let server = locus_tests::start_server(dir.path()).await;
        let mut client = LocusClient::connect(server.url()).await.expect("connects");
        // The first answer comes once the store is open and replayed.
        client.ping().await.expect("ping");
        println!(
            "server open and replayed after {:.1} s",
            started.elapsed().as_secs_f64()
        );

        let mut times = Vec::new();
        for _ in 0..21 {
            let t = Instant::now();
            let page = client
                .list_events(Some(RARE), 100, "")
                .await
                .expect("list");
            times.push(t.elapsed());
            assert_eq!(page.events.len(), rare.min(100), "first page size");
        }
        let first = times[0];
        let mut warm = times[1..].to_vec();
        warm.sort_unstable();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        println!(
            "first page of {RARE:?} (100 per page): first call {:.2} ms, then p50 {:.2} ms, max {:.2} ms over {} calls",
            ms(first),
            ms(warm[warm.len() / 2]),
            ms(warm[warm.len() - 1]),
            warm.len()
        );

        // Every page, 10 at a time: all the rare events, once each, in id order.
        let t = Instant::now();
        let mut token = String::new();
        let mut ids = Vec::new();
        let mut pages = 0;
        loop {
            let page = client
                .list_events(Some(RARE), 10, &token)
                .await
                .expect("list");
            pages += 1;
            ids.extend(page.events.iter().map(|e| e.event_id));
            if page.next_page_token.is_empty() {
                break;
            }
            token = page.next_page_token;
        }
        assert_eq!(ids.len(), rare, "every rare event listed once");
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "in id order");
        println!(
            "all {rare} in {pages} pages of 10: {:.2} ms",
            ms(t.elapsed())
        );
        server.stop().await.expect("stops");
    });
}
