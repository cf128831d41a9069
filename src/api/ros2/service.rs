//! The intent-query service, `sea_msgs/srv/Query`, as rmw_zenoh serves one: a queryable on
//! the service's key; a request is a query whose payload is the request's CDR and whose
//! attachment names the client (sequence number, GID); the reply carries the response's CDR
//! and an attachment with the same sequence number and client GID, so the client can match
//! it. Every request gets a reply: an answer, or an `Affordances` whose outcome says why not.

use std::sync::Arc;

use futures::StreamExt as _;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::Instrument as _;
use zenoh::query::Query;

use super::msgs::{self, Header, QueryRequest, QueryResponse};
use super::node::{Node, now_ns};
use super::settings::Ros2Settings;
use super::translate;
use super::wire::{Attachment, EntityKind, Qos, hash};
use crate::api::state::AppState;
use crate::engine::stream::{Arrival, Work};
use crate::engine::{HeatmapFormat, HeatmapScope, Intent, PredictOptions};
use crate::error::SeaError;
use crate::telemetry::request::{self, Access, RequestScope};

/// The service type.
const ROS_TYPE: &str = "sea_msgs/srv/Query";
/// The service's requests in `sea_requests_total{route}` and the access log.
const ROUTE: &str = "ros2:Query";

/// The service, declared: requests queue here until a worker takes them.
pub struct Service {
    settings: Arc<Ros2Settings>,
    state: Arc<AppState>,
    requests: mpsc::Receiver<Query>,
    /// The replies of requests refused on arrival (full queue, draining), awaited on stop.
    refusals: TaskTracker,
    _queryable: zenoh::query::Queryable<()>,
}

impl Service {
    /// Declares the service (its queryable and its place in the graph).
    pub async fn declare(
        node: &Node,
        settings: Arc<Ros2Settings>,
        state: Arc<AppState>,
    ) -> anyhow::Result<Service> {
        let service = settings.query_service.clone();
        node.entity(
            EntityKind::Service,
            &service,
            ROS_TYPE,
            hash::QUERY,
            Qos::DEFAULT,
        )
        .await?;
        let key = super::wire::topic_key(settings.domain, &service, ROS_TYPE, hash::QUERY)?;
        // Requests beyond those computing wait here; beyond that they are refused at once.
        let (tx, requests) = mpsc::channel::<Query>(settings.max_inflight * 4);
        let runtime = tokio::runtime::Handle::current();
        let refusals = TaskTracker::new();
        let refused_on_arrival = refusals.clone();
        let queryable = node
            .session
            .declare_queryable(key.clone())
            .complete(true)
            .callback(move |query| {
                let (query, refused) = match tx.try_send(query) {
                    Ok(()) => return,
                    Err(mpsc::error::TrySendError::Full(q)) => {
                        (q, SeaError::Overloaded { retry_after_s: 1 })
                    }
                    Err(mpsc::error::TrySendError::Closed(q)) => {
                        (q, SeaError::NotReady("server is shutting down".into()))
                    }
                };
                let refused = Answer {
                    header: Header::default(),
                    model: Default::default(),
                    result: Err(refused),
                };
                refused_on_arrival.spawn_on(reply(query, refused), &runtime);
            })
            .await
            .map_err(|e| anyhow::anyhow!("queryable on {key}: {e}"))?;
        tracing::info!(service = %service, "ROS 2 query service ready");
        Ok(Service {
            settings,
            state,
            requests,
            refusals,
            _queryable: queryable,
        })
    }

    /// Answers requests until `stop`, then those already queued (refused: the server is
    /// draining), and returns.
    pub async fn serve(self, stop: CancellationToken) -> anyhow::Result<()> {
        let Service {
            settings,
            state,
            requests,
            refusals,
            _queryable,
        } = self;
        let mut requests = requests;
        let handle = |query: Query| {
            let (state, settings) = (state.clone(), settings.clone());
            async move {
                // A request like any other transport's: a scope, a span, and its end
                // counted by route and status (`ros2:Query`) and access-logged.
                let scope = RequestScope::new("ros2", None);
                let span = tracing::info_span!("ros2.query", request_id = %scope.id);
                let answer = scope
                    .clone()
                    .run(answer(&state, &settings, &query))
                    .instrument(span.clone())
                    .await;
                let status = match &answer.result {
                    Ok(_) => "OK",
                    Err(e) => e.code(),
                };
                let access = Access {
                    transport: "ros2",
                    route: ROUTE,
                    status,
                    latency: scope.arrived.elapsed(),
                    client: None,
                    bytes_in: query.payload().map(|p| p.len() as u64),
                    bytes_out: None,
                };
                request::finish(
                    &state.metrics,
                    state.edge.access_log,
                    &scope,
                    &span,
                    &access,
                );
                reply(query, answer).await;
            }
        };
        let mut running = futures::stream::FuturesUnordered::new();
        loop {
            tokio::select! {
                _ = stop.cancelled() => break,
                Some(()) = running.next(), if !running.is_empty() => {}
                query = requests.recv(), if running.len() < settings.max_inflight => match query {
                    Some(query) => running.push(handle(query)),
                    None => break,
                },
            }
        }
        // Draining: the requests already queued are answered (the engine refuses new work
        // by now, so at once); later ones are refused by the callback.
        requests.close();
        while let Some(query) = requests.recv().await {
            running.push(handle(query));
        }
        while running.next().await.is_some() {}
        drop(_queryable);
        // Every request that reached the queryable has its reply sent before the session closes.
        refusals.close();
        refusals.wait().await;
        Ok(())
    }
}

/// The answer to one request: the header of its image, the model that answers it.
struct Answer {
    header: Header,
    model: (String, String),
    result: Result<crate::engine::Prediction, SeaError>,
}

async fn answer(state: &AppState, settings: &Ros2Settings, query: &Query) -> Answer {
    let arrival = Arrival::now();
    let mut answer = Answer {
        header: Header::default(),
        model: Default::default(),
        result: Err(SeaError::BadRequest("query without a payload".into())),
    };
    let Some(payload) = query.payload() else {
        return answer;
    };
    let bytes = payload.to_bytes();
    let request = match msgs::decode::<QueryRequest>(&bytes, &settings.query_service) {
        Ok(r) => r,
        Err(e) => {
            answer.result = Err(e);
            return answer;
        }
    };
    answer.header = match request.image.data.is_empty() {
        false => request.image.header.clone(),
        true => request.compressed_image.header.clone(),
    };
    answer.result = predict(state, settings, request, arrival, &mut answer.model).await;
    answer
}

/// Answers `request` with the default model, naming it in `model`.
async fn predict(
    state: &AppState,
    settings: &Ros2Settings,
    request: QueryRequest,
    arrival: Arrival,
    model: &mut (String, String),
) -> Result<crate::engine::Prediction, SeaError> {
    let engine = state.engine("", "")?;
    *model = (engine.info().name.clone(), engine.info().version.clone());
    let image = match (
        request.image.data.is_empty(),
        request.compressed_image.data.is_empty(),
    ) {
        (false, true) => translate::image_input(request.image)?,
        (true, false) => translate::compressed_input(request.compressed_image)?,
        (false, false) => {
            return Err(SeaError::BadRequest(
                "send image or compressed_image, not both".into(),
            ));
        }
        (true, true) => {
            return Err(SeaError::BadRequest(
                "no image: send image or compressed_image".into(),
            ));
        }
    };
    let given = |s: String| (!s.is_empty()).then_some(s);
    let options = PredictOptions {
        top_k: (request.top_k > 0)
            .then_some(request.top_k as usize)
            .or(settings.top_k),
        threshold: (request.threshold >= 0.0)
            .then_some(request.threshold)
            .or(settings.threshold),
        // The top intention's peak, box and coverage come from its heatmap.
        heatmap: HeatmapFormat::U8,
        heatmaps: HeatmapScope::Top1,
        heatmap_size: settings.heatmap_size,
        intent: Intent {
            action: given(request.action),
            object: given(request.object),
            text: given(request.text),
            ..Intent::default()
        },
        priority: settings.priority,
    };
    let deadline = engine.deadline(None, arrival.at, settings.priority);
    let work = Work {
        engine,
        image,
        options,
    };
    // The answer is small: its reservation is released once computed.
    let (p, _reservation) = work
        .predict(deadline, arrival.freshness(None, None))
        .await?;
    Ok(p)
}

/// Replies to `query` with its answer as the service's response.
async fn reply(query: Query, answer: Answer) {
    let model = (answer.model.0.as_str(), answer.model.1.as_str());
    let affordances = translate::affordances(answer.header, model, answer.result);
    let payload = match msgs::encode(&QueryResponse { affordances }) {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(error = %e, "ROS 2 query response not encoded");
            return;
        }
    };
    // The client's sequence number and GID, echoed (none when its attachment is missing or
    // malformed: the reply still goes, and such a client cannot match it).
    let client = query
        .attachment()
        .and_then(|a| Attachment::decode(&a.to_bytes()).ok());
    let mut builder = query.reply(query.key_expr().clone(), payload);
    if let Some(c) = client {
        let echoed = Attachment {
            sequence_number: c.sequence_number,
            source_timestamp_ns: now_ns(),
            source_gid: c.source_gid,
        };
        builder = builder.attachment(echoed.encode().to_vec());
    }
    if let Err(e) = builder.await {
        tracing::warn!(error = %e, "ROS 2 query reply not sent");
    }
}
