//! `excavator`: the autonomous excavation service as a library — the machine
//! interface over CAN, the service (supervisor, store, API, telemetry) and what the
//! command-line tools share.
//!
//! - [`can`]: our CAN protocol (`deploy/excavator.dbc`): codec, receive checks,
//!   transports, candump logs.
//! - [`clock`]: the injected clock (real `CLOCK_MONOTONIC`, or simulated time at a
//!   speed factor).
//! - [`rt`]: the realtime control loop, its watchdogs and e-stop, the supervisor side
//!   of a pass, recording and replay.
//! - [`plc`]: the virtual PLC that runs the simulator behind the same frames, and its
//!   wiring to the loop.
//! - [`profile`]: machine profiles (`--machine FILE|thesis`) read and written as TOML.
//! - [`store`]: the SQLite history (sqlx), its one writer and the access tokens.
//! - [`recording`]: Rerun streams and recordings, fed from the service's stream.
//! - [`telemetry`]: the Prometheus metrics, named and described in one place.
//! - [`supervisor`]: the state of the service, its pure transitions, and the machine
//!   thread that drives the realtime path.

pub mod api;
pub mod can;
pub mod clock;
pub mod plc;
pub mod profile;
pub mod recording;
pub mod rt;
pub mod store;
pub mod supervisor;
pub mod telemetry;
