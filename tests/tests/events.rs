//! Pose events end to end: concurrency, durability across restarts,
//! validation at the door.

use locus_client::{ClientError, pb};
use locus_tests::{connect, sample_event, start_server};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_clients_then_restart_lists_every_event_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let url = server.url();
    let mut tasks = Vec::new();
    for c in 0..8 {
        let url = url.clone();
        tasks.push(tokio::spawn(async move {
            let mut client = connect(&url).await;
            let mut ids = Vec::new();
            for i in 0..125 {
                ids.push(client.record_event(&sample_event(c, i)).await.unwrap());
            }
            ids
        }));
    }
    let mut acknowledged = Vec::new();
    for (c, task) in tasks.into_iter().enumerate() {
        let ids = task.await.unwrap();
        assert!(
            ids.windows(2).all(|w| w[0] < w[1]),
            "client {c}: ids must increase"
        );
        acknowledged.extend(ids.into_iter().enumerate().map(|(i, id)| (id, c, i)));
    }
    server.stop().await.unwrap();

    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let listed = client.list_all_events(None).await.unwrap();
    assert_eq!(listed.len(), 1000);
    let ids: Vec<u64> = listed.iter().map(|e| e.event_id).collect();
    assert_eq!(
        ids,
        (1..=1000).collect::<Vec<u64>>(),
        "ids are dense and in order"
    );
    acknowledged.sort_unstable();
    for ((id, c, i), stored) in acknowledged.iter().zip(&listed) {
        assert_eq!(*id, stored.event_id);
        let event = stored.event.as_ref().unwrap();
        assert_eq!(event.object_type, format!("part-{c}"));
        assert_eq!(event.source, format!("client-{c}/{i}"));
    }
    // Paging by object type follows tokens and keeps id order.
    let of_three = client.list_all_events(Some("part-3")).await.unwrap();
    assert_eq!(of_three.len(), 125);
    assert!(of_three.windows(2).all(|w| w[0].event_id < w[1].event_id));
    let first_page = client.list_events(Some("part-3"), 100, "").await.unwrap();
    assert_eq!(first_page.events.len(), 100);
    assert!(!first_page.next_page_token.is_empty());
    server.stop().await.unwrap();
}

fn invalid_argument_field(err: ClientError) -> String {
    match err {
        ClientError::Status(s) => {
            assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
            s.message().to_owned()
        }
        other => panic!("expected a status, got {other}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_invalid_event_is_rejected_by_field_and_nothing_is_stored() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let valid = sample_event(0, 1).to_proto();
    let p = "locus.v1.RecordEventRequest.event";

    type Mutate = fn(&mut pb::PoseEvent);
    let cases: Vec<(&str, Mutate)> = vec![
        ("object_type", |e| e.object_type.clear()),
        ("object_type", |e| e.object_type = "x".repeat(129)),
        ("pose", |e| e.pose = None),
        ("pose.position", |e| {
            e.pose.as_mut().unwrap().position = None
        }),
        ("pose.position.x", |e| {
            e.pose.as_mut().unwrap().position.as_mut().unwrap().x = f64::NAN
        }),
        ("pose.position.z", |e| {
            e.pose.as_mut().unwrap().position.as_mut().unwrap().z = f64::INFINITY
        }),
        ("pose.orientation", |e| {
            e.pose.as_mut().unwrap().orientation = None
        }),
        ("pose.orientation", |e| {
            e.pose.as_mut().unwrap().orientation.as_mut().unwrap().w = 1.5
        }),
        ("pose.orientation.y", |e| {
            e.pose.as_mut().unwrap().orientation.as_mut().unwrap().y = f64::NAN
        }),
        ("action", |e| e.action = pb::Action::Unspecified.into()),
        ("action", |e| e.action = 99),
        ("time", |e| {
            e.time = Some(prost_types::Timestamp {
                seconds: 0,
                nanos: -1,
            })
        }),
        ("source", |e| e.source = "s".repeat(257)),
    ];
    for (field, mutate) in cases {
        let mut event = valid.clone();
        mutate(&mut event);
        let result = client
            .context()
            .record_event(pb::RecordEventRequest { event: Some(event) })
            .await;
        let message = invalid_argument_field(ClientError::Status(result.unwrap_err()));
        assert!(
            message.starts_with(&format!("{p}.{field}: ")),
            "{field}: got {message:?}"
        );
    }
    let missing = client
        .context()
        .record_event(pb::RecordEventRequest { event: None })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::InvalidArgument);
    assert!(missing.message().starts_with(&format!("{p}: ")));

    assert!(
        client.list_all_events(None).await.unwrap().is_empty(),
        "nothing invalid is stored"
    );

    // A near-unit quaternion is normalised and stored.
    let mut event = valid.clone();
    event.pose.as_mut().unwrap().orientation = Some(pb::Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0004,
    });
    let id = client
        .context()
        .record_event(pb::RecordEventRequest { event: Some(event) })
        .await
        .unwrap();
    assert_eq!(id.into_inner().event_id, 1);
    let stored = client.list_all_events(None).await.unwrap();
    let q = stored[0]
        .event
        .as_ref()
        .unwrap()
        .pose
        .as_ref()
        .unwrap()
        .orientation
        .unwrap();
    assert!((q.w - 1.0).abs() < 1e-12);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_import_keeps_the_events_before_an_invalid_one() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    let mut events: Vec<pb::RecordEventRequest> = (0..10)
        .map(|i| pb::RecordEventRequest {
            event: Some(sample_event(1, i).to_proto()),
        })
        .collect();
    events[7].event.as_mut().unwrap().action = 0;
    let err = client
        .context()
        .record_events(tokio_stream::iter(events))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("event #7"), "{}", err.message());
    assert!(
        err.message()
            .contains("locus.v1.RecordEventRequest.event.action")
    );
    assert_eq!(client.list_all_events(None).await.unwrap().len(), 7);

    let ok = client
        .record_events((0..5000).map(|i| sample_event(2, i)).collect())
        .await
        .unwrap();
    assert_eq!(ok.recorded, 5000);
    assert_eq!((ok.first_event_id, ok.last_event_id), (8, 5007));

    let big_page = client.list_events(None, 1001, "").await.unwrap_err();
    assert!(
        matches!(big_page, ClientError::Status(s) if s.code() == tonic::Code::InvalidArgument
        && s.message().starts_with("locus.v1.ListEventsRequest.page_size"))
    );
    server.stop().await.unwrap();
}
