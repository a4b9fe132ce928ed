//! The service's shared vocabulary: what the supervisor, the store, the API and the
//! recorder say to each other and to clients, in the lowest crate that needs it, so
//! that none of them imports another for a name.
//!
//! - [`ids`]: [`TrenchId`], [`CutId`], [`PassId`], each its own type, the plain integer
//!   on the wire.
//! - [`kinds`]: the event log's closed list of kinds ([`EventKind`]).
//! - [`telemetry`]: the Prometheus series, named and described in one place.
//! - [`stream`]: every message of the WebSocket stream, one enum ([`StreamMessage`]) in
//!   the OpenAPI document, from which the dashboard's TypeScript types are generated.
//! - [`views`]: the status, a pass, the live frames: what the API and the stream show.
//! - [`sim`]: the simulated machine's controls ([`sim::SimControl`]: the virtual PLC
//!   implements it, the API is handed one), its fault injection and its state.
//! - [`StreamText`]: a message on the stream, serialised once for every client.
//! - [`trench_file`]: where a trench's Rerun recording is written (the recorder writes
//!   it, the API serves it).

pub mod ids;
pub mod kinds;
pub mod sim;
pub mod stream;
pub mod telemetry;
pub mod views;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use ids::{CutId, PassId, RecordIds, TrenchId};
pub use kinds::EventKind;
pub use stream::{
    ClientMessage, CutFinished, EventMessage, PassFinished, PassStarted, StreamMessage,
    TrenchFinished,
};
pub use views::{
    ActiveView, EStopView, LiveFrame, LiveJoint, MachineView, PassView, PresenceView, ProfileView,
    Saturation, SceneView, StatusView, TerrainView,
};

/// A message on the stream, pre-serialised once for every client.
pub type StreamText = Arc<str>;

/// The file a trench's recording is written to.
pub fn trench_file(dir: &Path, trench_id: TrenchId) -> PathBuf {
    dir.join(format!("trench-{trench_id}.rrd"))
}
