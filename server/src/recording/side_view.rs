//! The one vocabulary of every Rerun recording the product writes (the service's and
//! the tools'): entity paths a person finds (`arm/boom`, `terrain`, `cut/desired`,
//! `joints/boom/command`, …), the timelines (`machine_time`, `tick`, `pass`), and how
//! each thing is drawn. The world frame is the trench line: x forward, y up, m.

use control_core::VALVE_LIMIT_MA;
use rerun::RecordingStream;

/// The joints, in the order of every `[_; 3]` of the controller.
pub const JOINTS: [&str; 3] = ["boom", "stick", "bucket"];
/// The arm's links, boom foot → elbow → wrist → tooth.
pub const ARM_LINKS: [&str; 3] = ["arm/boom", "arm/stick", "arm/bucket"];
pub const TIP: &str = "tip";
pub const TERRAIN: &str = "terrain";
pub const CUT_DESIRED: &str = "cut/desired";
pub const EVENTS: &str = "events";
pub const DXY_RMS: &str = "metrics/dxy_rms_m";
pub const THETA_RMS: &str = "metrics/theta_rms_rad";

/// Timelines.
pub const MACHINE_TIME: &str = "machine_time";
pub const TICK: &str = "tick";
pub const PASS: &str = "pass";

/// What is plotted per joint, with the unit of its values: (entity leaf, unit).
pub const JOINT_SERIES: [(&str, &str); 7] = [
    ("reference", "rad"),
    ("measured", "rad"),
    ("command", "mA"),
    ("limit_max", "mA"),
    ("limit_min", "mA"),
    ("dob", "mA"),
    ("ilc", "mA"),
];

/// `joints/{joint}/{series}`.
pub fn joint_path(joint: &str, series: &str) -> String {
    format!("joints/{joint}/{series}")
}

/// `passes/{id}/tip`: the bucket-tip trace of one pass.
pub fn pass_tip_path(pass: i64) -> String {
    format!("passes/{pass}/tip")
}

/// One tick of a joint, as the controller saw it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointTick {
    pub reference_rad: f64,
    pub measured_rad: f64,
    pub command_ma: f64,
    pub dob_ma: f64,
    pub ilc_ma: f64,
}

impl JointTick {
    /// The values in [`JOINT_SERIES`] order.
    pub fn series(&self) -> [f64; 7] {
        [
            self.reference_rad,
            self.measured_rad,
            self.command_ma,
            VALVE_LIMIT_MA,
            -VALVE_LIMIT_MA,
            self.dob_ma,
            self.ilc_ma,
        ]
    }
}

fn f32_points(points: &[[f64; 2]]) -> Vec<[f32; 2]> {
    points.iter().map(|p| [p[0] as f32, p[1] as f32]).collect()
}

/// Logs a polyline (terrain, desired cut) at the stream's current time.
pub fn log_profile(stream: &RecordingStream, path: &str, points_world_m: &[[f64; 2]]) {
    if points_world_m.is_empty() {
        return;
    }
    let _ = stream.log(
        path,
        &rerun::LineStrips2D::new([f32_points(points_world_m)]),
    );
}

/// Logs the arm (boom foot, elbow, wrist, tooth, world frame) as its three links and
/// the tip, at the stream's current time.
pub fn log_arm(stream: &RecordingStream, points_world_m: &[[f64; 2]; 4]) {
    let p = f32_points(points_world_m);
    for (k, link) in ARM_LINKS.iter().enumerate() {
        let _ = stream.log(*link, &rerun::LineStrips2D::new([[p[k], p[k + 1]]]));
    }
    let _ = stream.log(TIP, &rerun::Points2D::new([p[3]]));
}

/// Logs one tick of every joint at the stream's current time.
pub fn log_joints(stream: &RecordingStream, joints: &[JointTick; 3]) {
    for (name, j) in JOINTS.iter().zip(joints) {
        for ((series, _), value) in JOINT_SERIES.iter().zip(j.series()) {
            let _ = stream.log(joint_path(name, series), &rerun::Scalars::new([value]));
        }
    }
}

/// Logs a finished pass: its tip trace and its metrics on the `pass` timeline.
pub fn log_pass(
    stream: &RecordingStream,
    pass: i64,
    tip_trace_world_m: &[[f64; 2]],
    dxy_rms_m: Option<f64>,
    theta_rms_rad: Option<f64>,
) {
    stream.set_time_sequence(PASS, pass);
    log_profile(stream, &pass_tip_path(pass), tip_trace_world_m);
    if let Some(d) = dxy_rms_m {
        let _ = stream.log(DXY_RMS, &rerun::Scalars::new([d]));
    }
    if let Some(t) = theta_rms_rad {
        let _ = stream.log(THETA_RMS, &rerun::Scalars::new([t]));
    }
}

/// Logs a text event (e-stop, fault, state change, pass outcome).
pub fn log_event(stream: &RecordingStream, text: &str) {
    let _ = stream.log(EVENTS, &rerun::TextLog::new(text.to_owned()));
}
