//! The HTTP/WebSocket API (axum, tower-http): `/healthz`, the versioned JSON API under
//! `/api/v1` with bearer tokens and roles, the live stream, and the OpenAPI document
//! of every route at `/api/openapi.json` (utoipa). Errors are
//! `{"error": {"code", "message"}}`; bodies are limited, unknown fields refused; no
//! CORS headers are sent (the dashboard is served from the same origin).

pub mod auth;
pub mod error;
pub mod host;
pub mod listen;
pub mod refusals;
pub mod routes;
pub mod storage;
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

use excavator_store::{Alarms, Store, WriteQueue};
use excavator_supervisor::actor::{StreamText, SupervisorHandle};

/// Largest request body, bytes.
pub const BODY_LIMIT_BYTES: usize = 16 * 1024;

/// A request body that has not arrived whole within this is refused: with the
/// listener's header read timeout, no request can hold its connection for long by
/// sending slowly.
pub const BODY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// The dashboard's Content-Security-Policy: its own scripts, styles, images and
/// WebSocket only; no inline script or style, no plugin, never inside a frame.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; \
     style-src 'self'; img-src 'self' data:; connect-src 'self'; object-src 'none'; \
     base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// What every handler shares.
#[derive(Clone, Debug)]
pub struct AppState {
    pub store: Store,
    pub writes: WriteQueue,
    pub supervisor: SupervisorHandle,
    pub alarms: Alarms,
    pub stream: broadcast::Sender<StreamText>,
    pub stream_stats: Arc<stream::StreamStats>,
    /// The tokens held in memory (e-stops and open streams are checked against them).
    pub tokens: auth::TokenWatch,
    /// Refused requests per peer: past its bucket a peer gets 429 (never the e-stop).
    pub refusals: Arc<refusals::RefusalLimiter>,
    pub defaults: routes::Defaults,
    pub max_trench_length_m: f64,
    pub cut_length_m: f64,
    pub allowed_origins: Arc<Vec<String>>,
    /// The latest scene and terrain messages of the stream.
    pub scene: Arc<std::sync::Mutex<SceneCache>>,
    /// The virtual PLC's fault injection (simulated machine only).
    pub sim_faults: Option<Arc<dyn excavator_protocol::sim::SimControl>>,
    /// Where the Rerun recordings are written (`--rerun-save`).
    pub recordings: Option<std::path::PathBuf>,
    /// The Prometheus recorder (`GET /metrics`), when installed.
    pub metrics: Option<metrics_exporter_prometheus::PrometheusHandle>,
}

pub use excavator_supervisor::machine::SceneCache;

#[cfg(test)]
mod tests {
    #[test]
    fn a_token_in_the_query_is_redacted() {
        let uri: axum::http::Uri = "/api/v1/stream?a=1&token=exc_secret&TOKEN=x"
            .parse()
            .unwrap_or_default();
        assert_eq!(
            super::redacted_uri(&uri),
            "/api/v1/stream?a=1&token=REDACTED&TOKEN=REDACTED"
        );
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "excavator",
        description = "Autonomous trench digging with a hydraulic excavator (P-DOB-ILC): commands, e-stop, history and the live stream. Any software stop is in addition to, never instead of, the machine's hardwired e-stop."
    ),
    modifiers(&BearerAuth),
    // The stream's messages (GET /api/v1/stream is a WebSocket, so no route names them):
    // the dashboard's TypeScript types are generated from these.
    components(schemas(
        excavator_protocol::StreamMessage,
        excavator_protocol::ClientMessage,
        excavator_protocol::EventKind,
    )),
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

/// The routes under `/api/v1`, before authentication is layered on.
fn v1_routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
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
        .routes(routes!(routes::resume))
        .routes(routes!(routes::estop))
        .routes(routes!(routes::estop_reset))
        .routes(routes!(routes::trenches))
        .routes(routes!(routes::trenches_csv))
        .routes(routes!(routes::trench))
        .routes(routes!(routes::trench_recording))
        .routes(routes!(routes::trench_profile))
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
}

/// The OpenAPI document of the router (`GET /api/openapi.json`), without a service:
/// what `web/openapi.json` holds and the dashboard's types are generated from.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let (_, api) = OpenApiRouter::<AppState>::with_openapi(ApiDoc::openapi())
        .routes(routes!(routes::healthz))
        .merge(v1_routes())
        .split_for_parts();
    finish_document(api)
}

/// The API router and its OpenAPI document.
pub fn router(state: AppState) -> (Router, utoipa::openapi::OpenApi) {
    let v1 = v1_routes()
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            storage::refuse_new_digging_when_full,
        ))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::authenticate,
        ));
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(routes::healthz))
        .merge(v1)
        .split_for_parts();
    let api = finish_document(api);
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
        // Whatever else the service serves (the dashboard's files), an `/api` path it
        // does not know is the API's JSON 404, never the web app.
        .route("/api", axum::routing::any(no_such_route))
        .route("/api/{*rest}", axum::routing::any(no_such_route))
        .fallback(no_such_route)
        .method_not_allowed_fallback(method_not_allowed);
    (common_layers(router, state), api)
}

/// The e-stop reserve's router (`serve --estop-listen`): `/healthz`, the status and
/// the e-stop only, authenticated and audited as on the general listener.
pub fn reserve_router(state: AppState) -> Router {
    let v1 = Router::new()
        .route("/api/v1/status", axum::routing::get(routes::status))
        .route("/api/v1/estop", axum::routing::post(routes::estop))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::authenticate,
        ));
    let router = Router::new()
        .route("/healthz", axum::routing::get(routes::healthz))
        .merge(v1)
        .fallback(|| async {
            error::ApiError::not_found(
                "the e-stop reserve serves only /healthz, GET /api/v1/status and POST /api/v1/estop",
            )
            .into_response()
        })
        .method_not_allowed_fallback(method_not_allowed);
    common_layers(router, state)
}

async fn no_such_route() -> axum::response::Response {
    error::ApiError::not_found("no such route").into_response()
}

async fn method_not_allowed() -> axum::response::Response {
    error::ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "this route does not take that method (see /api/openapi.json)",
    )
    .into_response()
}

/// The layers of every API route: the Host check, metrics, the body's size and time
/// limits, `nosniff`, the request span.
fn common_layers(router: Router<AppState>, state: AppState) -> Router {
    router
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            host::check,
        ))
        .layer(axum::middleware::from_fn(count_request))
        .layer(DefaultBodyLimit::max(BODY_LIMIT_BYTES))
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(
            BODY_TIMEOUT,
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(TraceLayer::new_for_http().make_span_with(request_span))
        .with_state(state)
}

/// The span of a request, as tower-http's default (method, URI, version at debug
/// level), but with the URI's token redacted: the stream's `?token=` never reaches a
/// log at any level.
fn request_span<B>(req: &axum::http::Request<B>) -> tracing::Span {
    tracing::debug_span!(
        "request",
        method = %req.method(),
        uri = %redacted_uri(req.uri()),
        version = ?req.version(),
    )
}

/// `uri` with the value of every `token` query parameter replaced by `REDACTED`.
pub fn redacted_uri(uri: &axum::http::Uri) -> String {
    let path = uri.path();
    match uri.query() {
        None => path.to_owned(),
        Some(query) => {
            let query: Vec<String> = query
                .split('&')
                .map(|kv| match kv.split_once('=') {
                    Some((k, _)) if k.eq_ignore_ascii_case("token") => format!("{k}=REDACTED"),
                    _ => kv.to_owned(),
                })
                .collect();
            format!("{path}?{}", query.join("&"))
        }
    }
}

/// `router` with the dashboard's files from `web` (its `index.html` for every other
/// path, so that the dashboard's own routes load it), or, when the dashboard is not
/// built, a page at `/` that says how to build it; then [`security_headers`]. Both
/// `excavator serve` and `excavator site` serve the dashboard through this.
pub fn with_dashboard(router: Router, web: Option<&std::path::Path>) -> Router {
    let app = match web {
        Some(dir) => router.fallback_service(
            tower_http::services::ServeDir::new(dir)
                .fallback(tower_http::services::ServeFile::new(dir.join("index.html"))),
        ),
        None => router.route("/", axum::routing::get(no_dashboard)),
    };
    security_headers(app)
}

async fn no_dashboard() -> axum::response::Html<&'static str> {
    axum::response::Html(
        "<!doctype html><html lang=\"en\"><meta charset=\"utf-8\"><title>excavator</title>\
         <body><h1>excavator</h1><p>The dashboard is not built here: \
         <code>./deploy/run.sh</code> builds it into <code>web/dist</code> \
         (or give its directory with <code>--web</code>). \
         The API is under <code>/api/v1</code>.</p>\
         <p><strong>Safety:</strong> any software stop is an addition to, never a replacement \
         for, the machine's hardwired emergency stop.</p></body></html>",
    )
}

/// The headers of every response, the dashboard's files included: a strict CSP
/// ([`CONTENT_SECURITY_POLICY`]), never framed (`frame-ancestors 'none'` and
/// `X-Frame-Options: DENY` for older browsers), `nosniff`, and no `Referer` (a
/// dashboard URL may carry a token).
pub fn security_headers(router: Router) -> Router {
    let set = |name, value: &'static str| {
        SetResponseHeaderLayer::if_not_present(name, HeaderValue::from_static(value))
    };
    router
        .layer(set(
            header::CONTENT_SECURITY_POLICY,
            CONTENT_SECURITY_POLICY,
        ))
        .layer(set(header::X_FRAME_OPTIONS, "DENY"))
        .layer(set(header::X_CONTENT_TYPE_OPTIONS, "nosniff"))
        .layer(set(header::REFERRER_POLICY, "no-referrer"))
}

/// The document's parts no route declares: the errors every route may answer, and the
/// document's own route.
fn finish_document(mut api: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    declare_common_errors(&mut api);
    api.paths.paths.insert(
        "/api/openapi.json".into(),
        utoipa::openapi::path::PathItem::new(
            utoipa::openapi::HttpMethod::Get,
            utoipa::openapi::path::OperationBuilder::new()
                .summary(Some("This OpenAPI document"))
                .tag("service")
                .response(
                    "200",
                    utoipa::openapi::ResponseBuilder::new()
                        .description("the document (OpenAPI 3.1)")
                        .content(
                            "application/json",
                            utoipa::openapi::Content::new(Some(
                                utoipa::openapi::ObjectBuilder::new(),
                            )),
                        )
                        .build(),
                )
                .build(),
        ),
    );
    api
}

/// Declares, on every operation of the document, the errors that the layers and
/// extractors it goes through answer whatever the handler: the authentication of
/// `/api/v1` (401 without a valid token; 429 to an address past its refusal limit,
/// never on the e-stop; 503 when the token store cannot be read or the service is
/// shutting down), the parameter extractors (400 for a path or query
/// parameter that does not parse; the stream's 400 when the request is not a WebSocket
/// upgrade), and the JSON body extractors `ApiJson`/`MaybeJson` (400 malformed JSON,
/// 413 past [`BODY_LIMIT_BYTES`], 415 not `application/json`, 422 a body that does not
/// fit the schema). Route-specific answers (403, 404, 409, …) stay on the routes.
fn declare_common_errors(api: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::path::Operation;
    use utoipa::openapi::security::SecurityRequirement;
    use utoipa::openapi::{Content, Ref, RefOr, ResponseBuilder};

    fn declare(op: &mut Operation, status: u16, description: &str) {
        op.responses
            .responses
            .entry(status.to_string())
            .or_insert_with(|| {
                RefOr::T(
                    ResponseBuilder::new()
                        .description(description)
                        .content(
                            "application/json",
                            Content::new(Some(Ref::from_schema_name("ErrorBody"))),
                        )
                        .build(),
                )
            });
    }

    for (path, item) in api.paths.paths.iter_mut() {
        let authenticated = path.starts_with("/api/v1/");
        for (method, op) in [
            ("GET", &mut item.get),
            ("PUT", &mut item.put),
            ("POST", &mut item.post),
            ("DELETE", &mut item.delete),
            ("PATCH", &mut item.patch),
        ] {
            let Some(op) = op else { continue };
            if authenticated {
                op.security.get_or_insert_with(|| {
                    vec![SecurityRequirement::new("bearer", Vec::<String>::new())]
                });
                declare(
                    op,
                    401,
                    "no access token, or one that is not valid (unknown or revoked)",
                );
                declare(
                    op,
                    503,
                    "the token store or the history is unavailable, or the service is shutting down",
                );
                // The refusal limit (`auth::authenticate`) answers before any lookup; it
                // never applies to the e-stop.
                if !(method == "POST" && path == "/api/v1/estop") {
                    declare(
                        op,
                        429,
                        "too many refused requests from this address: wait a few seconds, and use a valid token",
                    );
                }
            }
            if !(path == "/healthz" || (method == "POST" && path == "/api/v1/estop")) {
                declare(
                    op,
                    421,
                    "the Host names neither an address of this service nor an allowed origin (`--allow-origin`)",
                );
            }
            let has_parameters = op.parameters.as_ref().is_some_and(|p| !p.is_empty());
            if has_parameters {
                declare(
                    op,
                    400,
                    "a path or query parameter that does not parse or is out of range (the stream: not a WebSocket upgrade request)",
                );
            }
            if op.request_body.is_some() {
                declare(op, 400, "the body is not valid JSON");
                declare(op, 413, "the body is larger than the limit (16 KiB)");
                declare(op, 415, "the body is not `application/json`");
                declare(
                    op,
                    422,
                    "the body does not fit the schema: a missing or unknown field, a wrong type, a value out of range",
                );
            }
        }
    }
}

/// A request in `excavator_http_requests_in_flight` until it is dropped: answered, or
/// abandoned by a client that went away.
struct InFlight(metrics::Gauge);

impl InFlight {
    fn enter(gauge: metrics::Gauge) -> Self {
        gauge.increment(1.0);
        Self(gauge)
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.decrement(1.0);
    }
}

/// Counts every request by route (the matched pattern, never the raw path), method and
/// status, with its latency, and the requests being handled.
async fn count_request(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |m| m.as_str().to_owned());
    let method = req.method().as_str().to_owned();
    let _in_flight = InFlight::enter(metrics::gauge!(
        excavator_protocol::telemetry::HTTP_IN_FLIGHT,
        "route" => route.clone(),
        "method" => method.clone()
    ));
    let started = std::time::Instant::now();
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!(excavator_protocol::telemetry::HTTP_REQUESTS, "route" => route.clone(), "method" => method, "status" => status).increment(1);
    metrics::histogram!(excavator_protocol::telemetry::HTTP_LATENCY, "route" => route)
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
    metrics::gauge!(excavator_protocol::telemetry::WS_CLIENTS)
        .set(app.stream_stats.clients() as f64);
    metrics::counter!(excavator_protocol::telemetry::WS_DROPPED)
        .absolute(app.stream_stats.dropped.load(Relaxed));
    metrics::counter!(excavator_protocol::telemetry::WS_REFUSED)
        .absolute(app.stream_stats.refused.load(Relaxed));
    metrics::gauge!(excavator_protocol::telemetry::DB_QUEUE_DEPTH).set(app.writes.depth() as f64);
    metrics::counter!(excavator_protocol::telemetry::DB_WRITE_ERRORS)
        .absolute(app.writes.stats().errors.load(Relaxed));
    metrics::counter!(excavator_protocol::telemetry::DB_WRITES_REFUSED)
        .absolute(app.writes.stats().refused.load(Relaxed));
    metrics::counter!(excavator_protocol::telemetry::DB_WRITES_LOST)
        .absolute(app.writes.stats().lost.load(Relaxed));
    metrics::counter!(excavator_protocol::telemetry::AUDIT_DROPPED)
        .absolute(app.writes.stats().audit_dropped.load(Relaxed));
    metrics::gauge!(excavator_protocol::telemetry::DB_WRITE_LONGEST)
        .set(app.writes.stats().longest_write_us.load(Relaxed) as f64 * 1e-6);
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
