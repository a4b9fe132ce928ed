//! The HTTP/WebSocket API (axum, tower-http): `/healthz`, the versioned JSON API under
//! `/api/v1` with bearer tokens and roles, the live stream, and the OpenAPI document
//! of every route at `/api/openapi.json` (utoipa). Errors are
//! `{"error": {"code", "message"}}`; bodies are limited, unknown fields refused; no
//! CORS headers are sent (the dashboard is served from the same origin).

pub mod auth;
pub mod error;
pub mod routes;
pub mod stream;

use std::sync::Arc;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::IntoResponse;
use tokio::sync::broadcast;
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::trace::TraceLayer;
use utoipa::OpenApi;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::store::{Alarms, Store, WriteQueue};
use crate::supervisor::actor::{StreamText, SupervisorHandle};

/// Largest request body, bytes.
pub const BODY_LIMIT_BYTES: usize = 16 * 1024;

/// What every handler shares.
#[derive(Clone, Debug)]
pub struct AppState {
    pub store: Store,
    pub writes: WriteQueue,
    pub supervisor: SupervisorHandle,
    pub alarms: Alarms,
    pub stream: broadcast::Sender<StreamText>,
    pub stream_stats: Arc<stream::StreamStats>,
    pub defaults: routes::Defaults,
    pub max_trench_length_m: f64,
    pub cut_length_m: f64,
    pub allowed_origins: Arc<Vec<String>>,
    /// The latest scene and terrain messages of the stream.
    pub scene: Arc<std::sync::Mutex<SceneCache>>,
    /// The virtual PLC's fault injection (simulated machine only).
    pub sim_faults: Option<Arc<crate::plc::PlcControl>>,
    /// Where the Rerun recordings are written (`--rerun-save`).
    pub recordings: Option<std::path::PathBuf>,
    /// The Prometheus recorder (`GET /metrics`), when installed.
    pub metrics: Option<metrics_exporter_prometheus::PrometheusHandle>,
}

pub use crate::supervisor::machine::SceneCache;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "excavator",
        description = "Autonomous trench digging with a hydraulic excavator (P-DOB-ILC): commands, e-stop, history and the live stream. Any software stop is in addition to, never instead of, the machine's hardwired e-stop."
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "service"), (name = "status"), (name = "commands"), (name = "estop"),
        (name = "history"), (name = "stream"), (name = "tokens"), (name = "simulation")
    )
)]
struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The API router and its OpenAPI document.
pub fn router(state: AppState) -> (Router, utoipa::openapi::OpenApi) {
    let v1 = OpenApiRouter::new()
        .routes(routes!(routes::status))
        .routes(routes!(routes::whoami))
        .routes(routes!(routes::config))
        .routes(routes!(routes::scene))
        .routes(routes!(routes::dig_pass))
        .routes(routes!(routes::auto_cut))
        .routes(routes!(routes::auto_trench))
        .routes(routes!(routes::tram))
        .routes(routes!(routes::stop))
        .routes(routes!(routes::abort))
        .routes(routes!(routes::estop))
        .routes(routes!(routes::estop_reset))
        .routes(routes!(routes::trenches))
        .routes(routes!(routes::trench))
        .routes(routes!(routes::trench_recording))
        .routes(routes!(routes::cut))
        .routes(routes!(routes::passes))
        .routes(routes!(routes::pass))
        .routes(routes!(routes::samples_csv))
        .routes(routes!(routes::events))
        .routes(routes!(routes::audit))
        .routes(routes!(routes::sim_faults, routes::inject_sim_faults))
        .routes(routes!(routes::list_tokens, routes::create_token))
        .routes(routes!(routes::revoke_token))
        .routes(routes!(stream::stream))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::authenticate,
        ));
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(routes::healthz))
        .merge(v1)
        .split_for_parts();
    let mut api = api;
    api.paths.paths.insert(
        "/api/openapi.json".into(),
        utoipa::openapi::path::PathItem::new(
            utoipa::openapi::HttpMethod::Get,
            utoipa::openapi::path::OperationBuilder::new()
                .summary(Some("This OpenAPI document"))
                .tag("service")
                .response("200", utoipa::openapi::Response::new("the document"))
                .build(),
        ),
    );
    let doc = Arc::new(api.to_json().unwrap_or_default());
    let router = router
        .route(
            "/api/openapi.json",
            axum::routing::get(move || {
                let doc = Arc::clone(&doc);
                async move {
                    (
                        [(header::CONTENT_TYPE, "application/json")],
                        doc.as_str().to_owned(),
                    )
                }
            }),
        )
        .route("/metrics", axum::routing::get(metrics_text))
        .fallback(|| async { error::ApiError::not_found("no such route").into_response() })
        .layer(axum::middleware::from_fn(count_request))
        .layer(DefaultBodyLimit::max(BODY_LIMIT_BYTES))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(TraceLayer::new_for_http())
        .with_state(state);
    (router, api)
}

/// Counts every request by route (the matched pattern, never the raw path), method and
/// status, with its latency.
async fn count_request(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |m| m.as_str().to_owned());
    let method = req.method().as_str().to_owned();
    let started = std::time::Instant::now();
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!(crate::telemetry::HTTP_REQUESTS, "route" => route.clone(), "method" => method, "status" => status).increment(1);
    metrics::histogram!(crate::telemetry::HTTP_LATENCY, "route" => route)
        .record(started.elapsed().as_secs_f64());
    response
}

/// `GET /metrics`: the Prometheus text format (no token, like any scrape target;
/// nothing in it is secret).
async fn metrics_text(
    axum::extract::State(app): axum::extract::State<AppState>,
) -> axum::response::Response {
    let Some(handle) = &app.metrics else {
        return error::ApiError::not_found("metrics are not enabled").into_response();
    };
    use std::sync::atomic::Ordering::Relaxed;
    metrics::gauge!(crate::telemetry::WS_CLIENTS)
        .set(app.stream_stats.clients.load(Relaxed) as f64);
    metrics::counter!(crate::telemetry::WS_DROPPED)
        .absolute(app.stream_stats.dropped.load(Relaxed));
    metrics::gauge!(crate::telemetry::DB_QUEUE_DEPTH).set(app.writes.depth() as f64);
    metrics::counter!(crate::telemetry::DB_WRITE_ERRORS)
        .absolute(app.writes.stats().errors.load(Relaxed));
    metrics::counter!(crate::telemetry::DB_WRITES_REFUSED)
        .absolute(app.writes.stats().refused.load(Relaxed));
    metrics::counter!(crate::telemetry::DB_WRITES_LOST)
        .absolute(app.writes.stats().lost.load(Relaxed));
    handle.run_upkeep();
    (
        StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        handle.render(),
    )
        .into_response()
}
