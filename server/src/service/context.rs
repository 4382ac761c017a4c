//! `locus.v1.Context`: pose events and what is learned from them.

use std::sync::Arc;

use locus_proto::v1 as pb;
use locus_proto::v1::context_server::Context;
use tokio::sync::broadcast::{self, error::RecvError};
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::engine::Engine;
use crate::events::{ObjectType, PoseEvent};
use crate::learner::ConstraintChange;
use crate::store::EventQuery;

use super::convert::Declaration;
use super::convert::context::{
    ConstraintFilter, ConstraintWatch, ObjectConfiguration, ObjectForget, StablePosesQuery,
    forgotten_to_proto, learned_stable_poses_to_proto, list_events_response,
    listed_constraint_to_proto, stable_poses_response,
};

/// Events per append while importing a stream: large enough to amortise the
/// fsync, small enough to bound memory.
const IMPORT_CHUNK: usize = 4096;

pub struct ContextService {
    engine: Arc<Engine>,
}

impl ContextService {
    pub fn new(engine: Arc<Engine>) -> Self {
        Self { engine }
    }
}

fn record_span_object_type(object_type: &str) {
    tracing::Span::current().record("object_type", object_type);
}

#[tonic::async_trait]
impl Context for ContextService {
    async fn record_event(
        &self,
        request: Request<pb::RecordEventRequest>,
    ) -> Result<Response<pb::RecordEventResponse>, Status> {
        let event = PoseEvent::try_from(request.into_inner())?;
        record_span_object_type(event.object_type.as_str());
        let ids = self.engine.record(vec![event]).await?;
        let event_id = ids.first().map_or(0, |id| id.0);
        Ok(Response::new(pb::RecordEventResponse { event_id }))
    }

    async fn record_events(
        &self,
        request: Request<Streaming<pb::RecordEventRequest>>,
    ) -> Result<Response<pb::RecordEventsResponse>, Status> {
        let mut stream = request.into_inner();
        let mut chunk = Vec::with_capacity(IMPORT_CHUNK);
        let mut response = pb::RecordEventsResponse::default();
        let mut index = 0u64;
        let flush = async |chunk: &mut Vec<_>, response: &mut pb::RecordEventsResponse| {
            let ids = self.engine.record(std::mem::take(chunk)).await?;
            if let (Some(first), Some(last)) = (ids.first(), ids.last()) {
                if response.first_event_id == 0 {
                    response.first_event_id = first.0;
                }
                response.last_event_id = last.0;
                response.recorded += ids.len() as u64;
            }
            Ok::<_, Status>(())
        };
        while let Some(message) = stream.next().await {
            match PoseEvent::try_from(message?) {
                Ok(event) => chunk.push(event),
                Err(violation) => {
                    flush(&mut chunk, &mut response).await?;
                    return Err(Status::invalid_argument(format!(
                        "event #{index} of the stream (the {} before it are stored): {violation}",
                        response.recorded
                    )));
                }
            }
            index += 1;
            if chunk.len() == IMPORT_CHUNK {
                flush(&mut chunk, &mut response).await?;
            }
        }
        flush(&mut chunk, &mut response).await?;
        Ok(Response::new(response))
    }

    async fn list_events(
        &self,
        request: Request<pb::ListEventsRequest>,
    ) -> Result<Response<pb::ListEventsResponse>, Status> {
        let query = EventQuery::try_from(request.into_inner())?;
        let engine = self.engine.clone();
        let page = tokio::task::spawn_blocking(move || engine.list_events(&query))
            .await
            .map_err(|e| Status::internal(format!("list task failed: {e}")))??;
        Ok(Response::new(list_events_response(&page)))
    }

    async fn list_constraints(
        &self,
        request: Request<pb::ListConstraintsRequest>,
    ) -> Result<Response<pb::ListConstraintsResponse>, Status> {
        let filter = ConstraintFilter::try_from(request.into_inner())?;
        let constraints = self
            .engine
            .listed_constraints(filter.object_type.as_ref(), filter.include_retired)?
            .iter()
            .filter(|l| filter.admits(l))
            .map(listed_constraint_to_proto)
            .collect();
        Ok(Response::new(pb::ListConstraintsResponse { constraints }))
    }

    async fn get_stable_poses(
        &self,
        request: Request<pb::GetStablePosesRequest>,
    ) -> Result<Response<pb::GetStablePosesResponse>, Status> {
        let StablePosesQuery { object_type } = request.into_inner().try_into()?;
        record_span_object_type(object_type.as_str());
        let stored = self.engine.predicted_stable_poses(&object_type);
        let predicted = stored.as_ref().map(|m| &m.predicted);
        let stable_poses = {
            let learner = self.engine.learner()?;
            learned_stable_poses_to_proto(
                &object_type,
                learner.stable_poses(&object_type),
                predicted,
                learner.config().stable_pose_angle,
            )
        };
        Ok(Response::new(stable_poses_response(
            &object_type,
            stable_poses,
            predicted,
        )))
    }

    type WatchConstraintsStream = std::pin::Pin<
        Box<dyn tokio_stream::Stream<Item = Result<pb::ConstraintChange, Status>> + Send>,
    >;

    async fn watch_constraints(
        &self,
        request: Request<pb::WatchConstraintsRequest>,
    ) -> Result<Response<Self::WatchConstraintsStream>, Status> {
        let ConstraintWatch {
            object_type,
            send_initial,
        } = request.into_inner().try_into()?;
        // Subscribe before reading the initial state, so no change falls in
        // between (a change may then arrive twice, never not at all).
        let changes = self.engine.watch();
        let initial = if send_initial {
            initial_changes(&self.engine, object_type.as_ref())?
        } else {
            Vec::new()
        };
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(forward_changes(
            self.engine.clone(),
            changes,
            object_type,
            initial,
            tx,
        ));
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn declare_constraint(
        &self,
        request: Request<pb::DeclareConstraintRequest>,
    ) -> Result<Response<pb::DeclareConstraintResponse>, Status> {
        let d = Declaration::try_from(request.into_inner())?;
        record_span_object_type(d.object_type.as_str());
        let engine = self.engine.clone();
        let c = tokio::task::spawn_blocking(move || {
            engine.declare(d.object_type, d.geometry, d.epsilon, d.stable_pose, d.role)
        })
        .await
        .map_err(|e| Status::internal(format!("declare task failed: {e}")))??;
        Ok(Response::new(pb::DeclareConstraintResponse {
            constraint: Some(listed_constraint_to_proto(
                &self.engine.listed_constraint(c)?,
            )),
        }))
    }

    async fn forget_object(
        &self,
        request: Request<pb::ForgetObjectRequest>,
    ) -> Result<Response<pb::ForgetObjectResponse>, Status> {
        let ObjectForget { object_type } = request.into_inner().try_into()?;
        record_span_object_type(object_type.as_str());
        let engine = self.engine.clone();
        let forgotten = tokio::task::spawn_blocking(move || engine.forget(&object_type))
            .await
            .map_err(|e| Status::internal(format!("forget task failed: {e}")))??;
        Ok(Response::new(forgotten_to_proto(forgotten)))
    }

    async fn configure_object(
        &self,
        request: Request<pb::ConfigureObjectRequest>,
    ) -> Result<Response<pb::ConfigureObjectResponse>, Status> {
        let ObjectConfiguration {
            object_type,
            epsilon,
        } = request.into_inner().try_into()?;
        let engine = self.engine.clone();
        let epsilon = tokio::task::spawn_blocking(move || engine.configure(&object_type, epsilon))
            .await
            .map_err(|e| Status::internal(format!("configure task failed: {e}")))??;
        Ok(Response::new(pb::ConfigureObjectResponse { epsilon }))
    }

    async fn list_object_configs(
        &self,
        request: Request<pb::ListObjectConfigsRequest>,
    ) -> Result<Response<pb::ListObjectConfigsResponse>, Status> {
        let pb::ListObjectConfigsRequest {} = request.into_inner();
        let learner = self.engine.learner()?;
        let configs = learner
            .configured_epsilons()
            .map(|(object_type, epsilon)| pb::ObjectConfig {
                object_type: object_type.as_str().to_owned(),
                epsilon,
            })
            .collect();
        Ok(Response::new(pb::ListObjectConfigsResponse { configs }))
    }

    async fn ping(
        &self,
        request: Request<pb::PingRequest>,
    ) -> Result<Response<pb::PingResponse>, Status> {
        let pb::PingRequest {} = request.into_inner();
        Ok(Response::new(pb::PingResponse {
            version: env!("CARGO_PKG_VERSION").into(),
        }))
    }
}

/// A watch's first messages, with `send_initial`: each constraint as
/// ListConstraints gives it (crop_epsilon filled), as CREATED; not the
/// provisional regions, for which no change is ever sent.
fn initial_changes(
    engine: &Engine,
    object_type: Option<&ObjectType>,
) -> Result<Vec<pb::ConstraintChange>, Status> {
    Ok(engine
        .listed_constraints(object_type, false)?
        .iter()
        .filter(|l| !l.provisional)
        .map(|l| pb::ConstraintChange {
            r#type: pb::ChangeType::Created.into(),
            constraint: Some(listed_constraint_to_proto(l)),
        })
        .collect())
}

/// Sends `initial`, then each change of `object_type` (of every type when
/// `None`) as it comes, until the client goes away, the server drains
/// (UNAVAILABLE), or the watcher falls behind (ABORTED).
async fn forward_changes(
    engine: Arc<Engine>,
    mut changes: broadcast::Receiver<ConstraintChange>,
    object_type: Option<ObjectType>,
    initial: Vec<pb::ConstraintChange>,
    tx: mpsc::Sender<Result<pb::ConstraintChange, Status>>,
) {
    for change in initial {
        if tx.send(Ok(change)).await.is_err() {
            return;
        }
    }
    let shutdown = engine.shutdown_token();
    loop {
        let next = tokio::select! {
            // Stop as soon as the client goes away.
            () = tx.closed() => return,
            // End the stream so the server's graceful drain can finish.
            () = shutdown.cancelled() => {
                WatchNext::End(Some(Status::unavailable("the server is shutting down; watch again")))
            }
            change = changes.recv() => watch_message(&engine, object_type.as_ref(), change),
        };
        match next {
            WatchNext::Send(message) => {
                if tx.send(Ok(*message)).await.is_err() {
                    return;
                }
            }
            WatchNext::Skip => {}
            WatchNext::End(status) => {
                if let Some(status) = status {
                    let _ = tx.send(Err(status)).await;
                }
                return;
            }
        }
    }
}

/// What a watcher is sent for one change.
enum WatchNext {
    /// Boxed: a change is large beside the other variants.
    Send(Box<pb::ConstraintChange>),
    /// A change of another object type.
    Skip,
    /// The stream ends, with this status last when there is one.
    End(Option<Status>),
}

/// One change from the engine's broadcast, as a watcher of `object_type`
/// is sent it: with the ε its crop uses, like ListConstraints.
fn watch_message(
    engine: &Engine,
    object_type: Option<&ObjectType>,
    change: Result<ConstraintChange, RecvError>,
) -> WatchNext {
    let (kind, constraint) = match change {
        Ok(ConstraintChange::Created(c)) => (pb::ChangeType::Created, c),
        Ok(ConstraintChange::Updated(c)) => (pb::ChangeType::Updated, c),
        Ok(ConstraintChange::Retired(c)) => (pb::ChangeType::Retired, c),
        Err(RecvError::Lagged(n)) => {
            return WatchNext::End(Some(Status::aborted(format!(
                "this watcher fell {n} changes behind; watch again with send_initial"
            ))));
        }
        Err(RecvError::Closed) => return WatchNext::End(None),
    };
    if object_type.is_some_and(|t| &constraint.object_type != t) {
        return WatchNext::Skip;
    }
    match engine.listed_constraint(constraint) {
        Ok(listed) => WatchNext::Send(Box::new(pb::ConstraintChange {
            r#type: kind.into(),
            constraint: Some(listed_constraint_to_proto(&listed)),
        })),
        Err(e) => WatchNext::End(Some(Status::from(e))),
    }
}
