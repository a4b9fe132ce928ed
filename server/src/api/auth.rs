//! Bearer tokens and roles (SERVICE.md "API"): the middleware finds the token
//! (`Authorization: Bearer …`, or `?token=` on the WebSocket stream, which browsers
//! cannot give a header), checks it against the stored hashes and puts the
//! [`Identity`] on the request; each route asks for its least role with
//! [`Require`]. Every request that is not a read — commands, e-stops, refused ones
//! too — goes into the audit log with the token's name, role and peer. Rows of
//! requests no valid token allowed (401, 403) may not take the write queue's last
//! places ([`crate::store::AUDIT_RESERVE`]): under a flood of them some are dropped,
//! counted, never the machine's records.

use std::marker::PhantomData;
use std::net::SocketAddr;

use axum::extract::{ConnectInfo, FromRequestParts, MatchedPath, Request, State};
use axum::http::request::Parts;
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::error::{ApiError, ErrorNote};
use crate::store::{Identity, Role, WriteOp};

fn bearer(req: &Request) -> Option<String> {
    if let Some(value) = req.headers().get(header::AUTHORIZATION) {
        let value = value.to_str().ok()?;
        let (scheme, token) = value.split_once(' ')?;
        return scheme
            .eq_ignore_ascii_case("bearer")
            .then(|| token.trim().to_owned());
    }
    // The browser-friendly form, for the stream only.
    if req.uri().path() == "/api/v1/stream" {
        return req.uri().query().and_then(|q| {
            q.split('&')
                .filter_map(|kv| kv.split_once('='))
                .find(|(k, _)| *k == "token")
                .map(|(_, v)| v.to_owned())
        });
    }
    None
}

/// Authenticates every `/api/v1` request and audits the ones that change something.
pub async fn authenticate(State(app): State<AppState>, mut req: Request, next: Next) -> Response {
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0.to_string());
    let method = req.method().clone();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| req.uri().path().to_owned(), |m| m.as_str().to_owned());
    let identity = match bearer(&req) {
        None => Err(ApiError::unauthorized(
            "an access token is required: Authorization: Bearer TOKEN",
        )),
        Some(token) => match app.store.verify_token(&token).await {
            Ok(Some(identity)) => Ok(identity),
            Ok(None) => Err(ApiError::unauthorized(
                "the access token is not valid (unknown or revoked)",
            )),
            Err(err) => Err(ApiError::from(err)),
        },
    };
    let (response, identity) = match identity {
        Ok(identity) => {
            req.extensions_mut().insert(identity.clone());
            (next.run(req).await, Some(identity))
        }
        Err(err) => (err.into_response(), None),
    };
    if method != Method::GET && method != Method::HEAD && method != Method::OPTIONS {
        let message = response
            .extensions()
            .get::<ErrorNote>()
            .map(|n| n.0.clone());
        let status = response.status();
        // A request no valid token allowed (401, 403) is what a flood is made of: its
        // row yields the queue's reserve to the machine's records. An allowed one is
        // queued like any record.
        let vouched = identity.is_some() && status != StatusCode::FORBIDDEN;
        let row = WriteOp::Audit {
            token_id: identity.as_ref().map(|i| i.token_id),
            token_name: identity.as_ref().map(|i| i.name.clone()),
            role: identity.as_ref().map(|i| i.role.as_str().to_owned()),
            peer,
            method: method.to_string(),
            route,
            status: status.as_u16(),
            message,
        };
        if vouched {
            app.writes.push(row);
        } else {
            app.writes.push_audit(row);
        }
    }
    response
}

/// A role a route requires.
pub trait RoleMarker: Send + Sync {
    const ROLE: Role;
    const WHAT: &'static str;
}

/// Read, stream, e-stop.
#[derive(Debug)]
pub struct Viewer;
/// Commands and reset.
#[derive(Debug)]
pub struct Operator;
/// Tokens and configuration.
#[derive(Debug)]
pub struct Manager;

impl RoleMarker for Viewer {
    const ROLE: Role = Role::Viewer;
    const WHAT: &'static str = "read the service";
}
impl RoleMarker for Operator {
    const ROLE: Role = Role::Operator;
    const WHAT: &'static str = "command the machine";
}
impl RoleMarker for Manager {
    const ROLE: Role = Role::Manager;
    const WHAT: &'static str = "manage tokens and configuration";
}

/// The caller's identity, with at least role `R`.
#[derive(Debug)]
pub struct Require<R>(pub Identity, pub PhantomData<R>);

impl<R: RoleMarker, S: Send + Sync> FromRequestParts<S> for Require<R> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        let identity = parts
            .extensions
            .get::<Identity>()
            .cloned()
            .ok_or_else(|| ApiError::unauthorized("an access token is required"))?;
        if identity.role < R::ROLE {
            return Err(ApiError::forbidden(format!(
                "the {} role may not {}: it needs the {} role (token {:?})",
                identity.role,
                R::WHAT,
                R::ROLE,
                identity.name
            )));
        }
        Ok(Require(identity, PhantomData))
    }
}
