//! `locus.v1.Context`: pose events and what is learned from them.

use std::sync::Arc;

use locus_proto::v1 as pb;
use locus_proto::v1::context_server::Context;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::engine::Engine;
use crate::events::{Compact, EventId, Timestamp};
use crate::learner::ConstraintChange;
use crate::store::EventQuery;

use super::convert::{self, FieldViolation, field};

/// Events per append while importing a stream: large enough to amortise the
/// fsync, small enough to bound memory.
const IMPORT_CHUNK: usize = 4096;
const DEFAULT_PAGE_SIZE: u32 = 100;
const MAX_PAGE_SIZE: u32 = 1000;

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

/// The opaque page token is the last listed id, prefixed to keep clients from
/// treating it as a number.
fn encode_page_token(after: EventId) -> String {
    format!("after-{}", after.0)
}

fn decode_page_token(token: &str) -> Result<Option<EventId>, FieldViolation> {
    if token.is_empty() {
        return Ok(None);
    }
    token
        .strip_prefix("after-")
        .and_then(|n| n.parse::<u64>().ok())
        .map(|n| Some(EventId(n)))
        .ok_or_else(|| {
            FieldViolation::new(
                field::<pb::ListEventsRequest>("page_token"),
                "is not a token from a previous ListEventsResponse",
            )
        })
}

#[tonic::async_trait]
impl Context for ContextService {
    async fn record_event(
        &self,
        request: Request<pb::RecordEventRequest>,
    ) -> Result<Response<pb::RecordEventResponse>, Status> {
        let pb::RecordEventRequest { event } = request.into_inner();
        let event = convert::required(&event, &field::<pb::RecordEventRequest>("event"))?;
        let event = convert::pose_event(
            event,
            &field::<pb::RecordEventRequest>("event"),
            Timestamp::now(),
        )?;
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
            let pb::RecordEventRequest { event } = message?;
            let checked = convert::required(&event, &field::<pb::RecordEventRequest>("event"))
                .and_then(|e| {
                    convert::pose_event(
                        e,
                        &field::<pb::RecordEventRequest>("event"),
                        Timestamp::now(),
                    )
                });
            match checked {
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
        let pb::ListEventsRequest {
            object_type,
            page_size,
            page_token,
            since,
            until,
        } = request.into_inner();
        let object_type = convert::optional_object_type(
            &object_type,
            &field::<pb::ListEventsRequest>("object_type"),
        )?;
        let limit = match page_size {
            0 => DEFAULT_PAGE_SIZE,
            n if n <= MAX_PAGE_SIZE => n,
            n => {
                return Err(FieldViolation::new(
                    field::<pb::ListEventsRequest>("page_size"),
                    format!("{n} is above the limit of {MAX_PAGE_SIZE}"),
                )
                .into());
            }
        };
        let since = since
            .map(|t| convert::timestamp(&t, &field::<pb::ListEventsRequest>("since")))
            .transpose()?;
        let until = until
            .map(|t| convert::timestamp(&t, &field::<pb::ListEventsRequest>("until")))
            .transpose()?;
        let query = EventQuery {
            object_type,
            after: decode_page_token(&page_token)?,
            since,
            until,
            limit: limit as usize,
        };
        let engine = self.engine.clone();
        let page = tokio::task::spawn_blocking(move || engine.list_events(&query))
            .await
            .map_err(|e| Status::internal(format!("list task failed: {e}")))??;
        Ok(Response::new(pb::ListEventsResponse {
            events: page
                .events
                .iter()
                .map(|e| pb::StoredEvent {
                    event_id: e.id.0,
                    event: Some(convert::pose_event_to_proto(&e.event)),
                })
                .collect(),
            next_page_token: page.next_after.map(encode_page_token).unwrap_or_default(),
        }))
    }

    async fn list_constraints(
        &self,
        request: Request<pb::ListConstraintsRequest>,
    ) -> Result<Response<pb::ListConstraintsResponse>, Status> {
        let pb::ListConstraintsRequest {
            object_type,
            kind,
            include_retired,
            role,
        } = request.into_inner();
        let object_type = convert::optional_object_type(
            &object_type,
            &field::<pb::ListConstraintsRequest>("object_type"),
        )?;
        let kind = convert::kind_filter(kind, &field::<pb::ListConstraintsRequest>("kind"))?;
        let role = convert::role_filter(role, &field::<pb::ListConstraintsRequest>("role"))?;
        let constraints = self
            .engine
            .listed_constraints(object_type.as_ref(), include_retired)?
            .into_iter()
            .filter(|l| kind.is_none_or(|k| l.constraint.kind() == k))
            .filter(|l| role.is_none_or(|r| l.constraint.role == r))
            .map(|l| pb::Constraint {
                crop_epsilon: l.crop_epsilon.unwrap_or(0.0),
                provisional: l.provisional,
                ..convert::constraint_to_proto(&l.constraint)
            })
            .collect();
        Ok(Response::new(pb::ListConstraintsResponse { constraints }))
    }

    async fn get_stable_poses(
        &self,
        request: Request<pb::GetStablePosesRequest>,
    ) -> Result<Response<pb::GetStablePosesResponse>, Status> {
        let pb::GetStablePosesRequest { object_type } = request.into_inner();
        let object_type = convert::object_type(
            &object_type,
            &field::<pb::GetStablePosesRequest>("object_type"),
        )?;
        record_span_object_type(object_type.as_str());
        let predicted = self.engine.predicted_stable_poses(&object_type);
        let learner = self.engine.learner()?;
        let tolerance = learner.config().stable_pose_angle;
        let stable_poses = learner
            .stable_poses(&object_type)
            .iter()
            .map(|p| {
                let matched = predicted
                    .as_ref()
                    .and_then(|m| m.predicted.matches_axis(&p.axis_in_object, tolerance));
                convert::stable_pose_to_proto(object_type.as_str(), p, matched)
            })
            .collect();
        drop(learner);
        let (predicted_stable_poses, symmetry, prediction_note) = match &predicted {
            Some(m) => (
                (0..m.predicted.poses().len())
                    .filter_map(|i| {
                        convert::predicted_stable_pose_to_proto(
                            object_type.as_str(),
                            &m.predicted,
                            i,
                        )
                    })
                    .collect(),
                Some(convert::symmetry_to_proto(m.predicted.symmetry())),
                m.predicted.note().unwrap_or_default().to_owned(),
            ),
            None => (
                Vec::new(),
                None,
                format!("no model is registered for object type {object_type:?}"),
            ),
        };
        Ok(Response::new(pb::GetStablePosesResponse {
            stable_poses,
            predicted_stable_poses,
            symmetry,
            prediction_note,
        }))
    }

    type WatchConstraintsStream = std::pin::Pin<
        Box<dyn tokio_stream::Stream<Item = Result<pb::ConstraintChange, Status>> + Send>,
    >;

    async fn watch_constraints(
        &self,
        request: Request<pb::WatchConstraintsRequest>,
    ) -> Result<Response<Self::WatchConstraintsStream>, Status> {
        let pb::WatchConstraintsRequest {
            object_type,
            send_initial,
        } = request.into_inner();
        let object_type = convert::optional_object_type(
            &object_type,
            &field::<pb::WatchConstraintsRequest>("object_type"),
        )?;
        // Subscribe before reading the initial state, so no change falls in
        // between (a change may then arrive twice, never not at all).
        let mut changes = self.engine.watch();
        let initial: Vec<pb::ConstraintChange> = if send_initial {
            let learner = self.engine.learner()?;
            learner
                .constraints()
                .filter(|c| !c.retired && object_type.as_ref().is_none_or(|t| &c.object_type == t))
                .map(|c| pb::ConstraintChange {
                    r#type: pb::ChangeType::Created.into(),
                    constraint: Some(convert::constraint_to_proto(c)),
                })
                .collect()
        } else {
            Vec::new()
        };
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        let shutdown = self.engine.shutdown_token();
        tokio::spawn(async move {
            for change in initial {
                if tx.send(Ok(change)).await.is_err() {
                    return;
                }
            }
            loop {
                let change = tokio::select! {
                    // Stop as soon as the client goes away.
                    () = tx.closed() => return,
                    // End the stream so the server's graceful drain can finish.
                    () = shutdown.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("the server is shutting down; watch again"))).await;
                        return;
                    }
                    c = changes.recv() => c,
                };
                let (kind, constraint) = match change {
                    Ok(ConstraintChange::Created(c)) => (pb::ChangeType::Created, c),
                    Ok(ConstraintChange::Updated(c)) => (pb::ChangeType::Updated, c),
                    Ok(ConstraintChange::Retired(c)) => (pb::ChangeType::Retired, c),
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                        let _ = tx
                            .send(Err(Status::aborted(format!(
                                "this watcher fell {n} changes behind; watch again with send_initial"
                            ))))
                            .await;
                        return;
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                };
                if object_type
                    .as_ref()
                    .is_some_and(|t| &constraint.object_type != t)
                {
                    continue;
                }
                let message = pb::ConstraintChange {
                    r#type: kind.into(),
                    constraint: Some(convert::constraint_to_proto(&constraint)),
                };
                if tx.send(Ok(message)).await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn declare_constraint(
        &self,
        request: Request<pb::DeclareConstraintRequest>,
    ) -> Result<Response<pb::DeclareConstraintResponse>, Status> {
        let pb::DeclareConstraintRequest { constraint } = request.into_inner();
        let parent = field::<pb::DeclareConstraintRequest>("constraint");
        let d = convert::declaration(convert::required(&constraint, &parent)?, &parent)?;
        record_span_object_type(d.object_type.as_str());
        let engine = self.engine.clone();
        let c = tokio::task::spawn_blocking(move || {
            engine.declare(d.object_type, d.geometry, d.epsilon, d.stable_pose, d.role)
        })
        .await
        .map_err(|e| Status::internal(format!("declare task failed: {e}")))??;
        Ok(Response::new(pb::DeclareConstraintResponse {
            constraint: Some(convert::constraint_to_proto(&c)),
        }))
    }

    async fn forget_object(
        &self,
        request: Request<pb::ForgetObjectRequest>,
    ) -> Result<Response<pb::ForgetObjectResponse>, Status> {
        let pb::ForgetObjectRequest { object_type } = request.into_inner();
        let object_type = convert::object_type(
            &object_type,
            &field::<pb::ForgetObjectRequest>("object_type"),
        )?;
        record_span_object_type(object_type.as_str());
        let engine = self.engine.clone();
        let forgotten = tokio::task::spawn_blocking(move || engine.forget(&object_type))
            .await
            .map_err(|e| Status::internal(format!("forget task failed: {e}")))??;
        let crate::engine::Forgotten {
            events,
            constraints,
            blacklist_entries,
        } = forgotten;
        Ok(Response::new(pb::ForgetObjectResponse {
            events_removed: events,
            constraints_removed: constraints,
            blacklist_entries_removed: blacklist_entries,
        }))
    }

    async fn configure_object(
        &self,
        request: Request<pb::ConfigureObjectRequest>,
    ) -> Result<Response<pb::ConfigureObjectResponse>, Status> {
        let pb::ConfigureObjectRequest {
            object_type,
            epsilon,
        } = request.into_inner();
        let object_type = convert::object_type(
            &object_type,
            &field::<pb::ConfigureObjectRequest>("object_type"),
        )?;
        let epsilon = if epsilon == 0.0 {
            None
        } else if !(epsilon.is_finite() && epsilon > 0.0 && epsilon <= 10.0) {
            return Err(FieldViolation::new(
                field::<pb::ConfigureObjectRequest>("epsilon"),
                format!("{} is not in (0, 10] m", Compact(epsilon)),
            )
            .into());
        } else {
            Some(epsilon)
        };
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
        _request: Request<pb::PingRequest>,
    ) -> Result<Response<pb::PingResponse>, Status> {
        Ok(Response::new(pb::PingResponse {
            version: env!("CARGO_PKG_VERSION").into(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_tokens_round_trip_and_garbage_is_rejected() {
        assert_eq!(
            decode_page_token(&encode_page_token(EventId(42))).unwrap(),
            Some(EventId(42))
        );
        assert_eq!(decode_page_token("").unwrap(), None);
        let err = decode_page_token("42").unwrap_err();
        assert_eq!(err.field, "locus.v1.ListEventsRequest.page_token");
    }
}
