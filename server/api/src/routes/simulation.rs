//! The simulated machine's faults (only with the virtual PLC) (OpenAPI tag `simulation`).

use super::*;

pub use excavator_protocol::sim::{
    FrameFaultsBody, FrameFaultsView, InjectedView, MAX_FRAME_COUNT, PlcReceivedView, PlcView,
    RxView, SimControl, SimFaultState, SimFaults, ValvesView,
};

/// The simulated machine's controls, or 404 on a real machine.
fn sim_control(app: &AppState) -> Result<&dyn SimControl, ApiError> {
    app.sim_faults
        .as_deref()
        .ok_or_else(|| ApiError::not_found("no simulated machine: the service runs real PLCs"))
}

/// The simulated machine's injected faults.
#[utoipa::path(get, path = "/api/v1/sim/faults", tag = "simulation", security(("bearer" = [])),
    responses((status = 200, body = SimFaultState), (status = 404, body = ErrorBody)))]
pub async fn sim_faults(
    State(app): State<AppState>,
    _: Require<Viewer>,
) -> Result<Json<SimFaultState>, ApiError> {
    Ok(Json(sim_control(&app)?.state()))
}

/// Injects faults into the simulated machine (its radio e-stop, silence of the PLC or of
/// one of its frames, corrupt, replayed and reordered frames either way), for training
/// and tests; a real machine has none (404). 422 for an invalid value, nothing changed.
#[utoipa::path(post, path = "/api/v1/sim/faults", tag = "simulation", security(("bearer" = [])),
    request_body = SimFaults,
    responses((status = 200, body = SimFaultState), (status = 404, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 422, body = ErrorBody)))]
pub async fn inject_sim_faults(
    State(app): State<AppState>,
    _: Require<Manager>,
    ApiJson(body): ApiJson<SimFaults>,
) -> Result<Json<SimFaultState>, ApiError> {
    sim_control(&app)?
        .inject(&body)
        .map(Json)
        .map_err(|err| ApiError::invalid(err.0))
}
