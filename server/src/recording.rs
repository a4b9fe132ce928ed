//! Rerun streams and recordings of the service (`serve --rerun-connect URL`,
//! `--rerun-save DIR`): a thread of its own reads the service's stream (the same JSON
//! messages the WebSocket clients get, from the same broadcast ring) and logs them with
//! the Rerun SDK. It never touches the control thread, and a slow or absent viewer only
//! makes this thread fall behind the ring and skip messages (counted): control and the
//! API never wait for it.
//!
//! What is logged, in the world frame along the trench line (x forward, y up, m):
//! `arm` (the links), `tip`, `terrain`, `cut/desired`, `passes/{id}/tip` (each pass's
//! bucket-tip trace); per joint `joints/{boom,stick,bucket}/{reference,measured}` (rad),
//! `…/command` with `…/limit_max`, `…/limit_min` (mA), `…/dob`, `…/ilc` (mA); per pass
//! `metrics/dxy_rms_m`, `metrics/theta_rms_rad` on the `pass` timeline; `events` as
//! text logs. Timelines: `machine_time`, `tick`, `pass`. With `--rerun-save DIR`, each
//! trench (and each lone auto cut or dig pass) is its own `.rrd` file:
//! `DIR/trench-{id}.rrd`, `cut-{id}.rrd`, `pass-{id}.rrd`.

use std::path::{Path, PathBuf};

use serde_json::Value;
use tokio::sync::broadcast;

use crate::supervisor::actor::StreamText;

const JOINTS: [&str; 3] = ["boom", "stick", "bucket"];

/// Where recordings go.
#[derive(Clone, Debug, Default)]
pub struct RecordingConfig {
    /// A viewer to stream to (`rerun+http://127.0.0.1:9876/proxy`).
    pub connect: Option<String>,
    /// A directory for one `.rrd` file per trench, lone cut or lone pass.
    pub save_dir: Option<PathBuf>,
}

/// The file a trench's recording is written to.
pub fn trench_file(dir: &Path, trench_id: i64) -> PathBuf {
    dir.join(format!("trench-{trench_id}.rrd"))
}

/// Starts the recorder thread on `stream`; `None` when nothing is asked.
pub fn start(
    config: RecordingConfig,
    stream: &broadcast::Sender<StreamText>,
) -> anyhow::Result<Option<std::thread::JoinHandle<()>>> {
    if config.connect.is_none() && config.save_dir.is_none() {
        return Ok(None);
    }
    if let Some(dir) = &config.save_dir {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("--rerun-save {}: {e}", dir.display()))?;
    }
    let live = match &config.connect {
        Some(url) => Some(
            rerun::RecordingStreamBuilder::new("excavator")
                .connect_grpc_opts(url.clone())
                .map_err(|e| anyhow::anyhow!("--rerun-connect {url}: {e}"))?,
        ),
        None => None,
    };
    let rx = stream.subscribe();
    let thread = std::thread::Builder::new()
        .name("rerun".into())
        .spawn(move || Recorder::new(live, config.save_dir).run(rx))?;
    Ok(Some(thread))
}

struct Recorder {
    live: Option<rerun::RecordingStream>,
    save_dir: Option<PathBuf>,
    file: Option<rerun::RecordingStream>,
    /// What the current file is for: ("trench" | "cut" | "pass", id).
    file_for: Option<(&'static str, i64)>,
    base_x_m: f64,
    cut_desired_m: Vec<[f64; 2]>,
    /// The pass whose tip trace is being collected.
    current_pass: Option<i64>,
    /// Tip traces of passes not announced finished yet (the announcement follows the
    /// commit, so the next pass may already run): a few at most.
    traces: std::collections::BTreeMap<i64, Vec<[f32; 2]>>,
    skipped: u64,
}

impl Recorder {
    fn new(live: Option<rerun::RecordingStream>, save_dir: Option<PathBuf>) -> Self {
        Self {
            live,
            save_dir,
            file: None,
            file_for: None,
            base_x_m: 0.0,
            cut_desired_m: Vec::new(),
            current_pass: None,
            traces: std::collections::BTreeMap::new(),
            skipped: 0,
        }
    }

    fn streams(&self) -> impl Iterator<Item = &rerun::RecordingStream> {
        self.live.iter().chain(self.file.iter())
    }

    fn run(mut self, mut rx: broadcast::Receiver<StreamText>) {
        loop {
            match rx.blocking_recv() {
                Ok(text) => {
                    if let Ok(v) = serde_json::from_str::<Value>(&text) {
                        if v["type"] == "shutdown" {
                            break;
                        }
                        self.message(&v);
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    self.skipped += n;
                    tracing::warn!(
                        skipped = self.skipped,
                        "the Rerun recorder fell behind the stream"
                    );
                }
                Err(broadcast::error::RecvError::Closed) => break,
            }
        }
        self.close_file();
    }

    fn open_file(&mut self, what: &'static str, id: i64) {
        let Some(path) = self
            .save_dir
            .as_ref()
            .map(|d| d.join(format!("{what}-{id}.rrd")))
        else {
            return;
        };
        self.close_file();
        match rerun::RecordingStreamBuilder::new("excavator").save(&path) {
            Ok(stream) => {
                self.file = Some(stream);
                self.file_for = Some((what, id));
                self.log_scene();
            }
            Err(err) => {
                tracing::error!(%err, path = %path.display(), "cannot write the Rerun recording")
            }
        }
    }

    fn close_file(&mut self) {
        if let Some(file) = self.file.take()
            && let Err(err) = file.flush_blocking()
        {
            tracing::error!(%err, "flushing the Rerun recording");
        }
        self.file_for = None;
    }

    fn world(&self, p: [f64; 2]) -> [f32; 2] {
        [(p[0] + self.base_x_m) as f32, p[1] as f32]
    }

    fn log_scene(&self) {
        if self.cut_desired_m.is_empty() {
            return;
        }
        let desired: Vec<[f32; 2]> = self.cut_desired_m.iter().map(|p| self.world(*p)).collect();
        for s in self.streams() {
            let _ = s.log("cut/desired", &rerun::LineStrips2D::new([desired.clone()]));
        }
    }

    fn event(&self, text: &str) {
        for s in self.streams() {
            let _ = s.log("events", &rerun::TextLog::new(text.to_owned()));
        }
    }

    fn message(&mut self, v: &Value) {
        let f =
            |p: &Value| -> Option<[f64; 2]> { Some([p.get(0)?.as_f64()?, p.get(1)?.as_f64()?]) };
        match v["type"].as_str().unwrap_or("") {
            "scene" => {
                self.cut_desired_m = v["cut_desired_m"]
                    .as_array()
                    .map(|a| a.iter().filter_map(f).collect())
                    .unwrap_or_default();
                self.log_scene();
            }
            "terrain" => {
                if let Some(b) = v["base_x_m"].as_f64() {
                    self.base_x_m = b;
                }
                let points: Vec<[f32; 2]> = v["points_m"]
                    .as_array()
                    .map(|a| {
                        a.iter()
                            .filter_map(f)
                            .map(|p| [p[0] as f32, p[1] as f32])
                            .collect()
                    })
                    .unwrap_or_default();
                for s in self.streams() {
                    let _ = s.log("terrain", &rerun::LineStrips2D::new([points.clone()]));
                }
                self.log_scene();
            }
            "telemetry" => self.telemetry(v),
            "pass_started" => {
                let id = v["pass_id"].as_i64().unwrap_or(0);
                // A lone pass or a lone cut gets its own file; a trench's passes go to
                // the trench's.
                if self.file_for.is_none() {
                    match (v["trench_id"].as_i64(), v["cut_id"].as_i64()) {
                        (Some(t), _) => self.open_file("trench", t),
                        (None, Some(c)) => self.open_file("cut", c),
                        (None, None) => self.open_file("pass", id),
                    }
                }
                self.current_pass = Some(id);
                self.traces.insert(id, Vec::new());
                while self.traces.len() > 4 {
                    self.traces.pop_first();
                }
                self.event(&format!("pass {id} started"));
            }
            "pass_finished" => {
                let p = &v["pass"];
                let id = p["id"].as_i64().unwrap_or(0);
                let trace = self.traces.remove(&id).unwrap_or_default();
                if self.current_pass == Some(id) {
                    self.current_pass = None;
                }
                for s in self.streams() {
                    s.set_time_sequence("pass", id);
                    if !trace.is_empty() {
                        let _ = s.log(
                            format!("passes/{id}/tip"),
                            &rerun::LineStrips2D::new([trace.clone()]),
                        );
                    }
                    if let Some(d) = p["dxy_rms_m"].as_f64() {
                        let _ = s.log("metrics/dxy_rms_m", &rerun::Scalars::new([d]));
                    }
                    if let Some(t) = p["theta_rms_rad"].as_f64() {
                        let _ = s.log("metrics/theta_rms_rad", &rerun::Scalars::new([t]));
                    }
                }
                self.event(&format!(
                    "pass {id} {}: d_xy RMS {:.3} m",
                    p["outcome"].as_str().unwrap_or("ended"),
                    p["dxy_rms_m"].as_f64().unwrap_or(f64::NAN)
                ));
                if matches!(self.file_for, Some(("pass", pid)) if pid == id) {
                    self.close_file();
                }
            }
            "cut_finished" => {
                let id = v["cut_id"].as_i64().unwrap_or(0);
                self.event(&format!(
                    "cut {id} {}",
                    v["status"].as_str().unwrap_or("ended")
                ));
                if matches!(self.file_for, Some(("cut", cid)) if cid == id) {
                    self.close_file();
                }
            }
            "trench_finished" => {
                let id = v["trench_id"].as_i64().unwrap_or(0);
                self.event(&format!(
                    "trench {id} {}",
                    v["status"].as_str().unwrap_or("ended")
                ));
                if matches!(self.file_for, Some(("trench", tid)) if tid == id) {
                    self.close_file();
                }
            }
            "event" => {
                let text = format!(
                    "{}: {}",
                    v["kind"].as_str().unwrap_or("event"),
                    v["message"].as_str().unwrap_or("")
                );
                self.event(&text);
            }
            _ => {}
        }
    }

    fn telemetry(&mut self, v: &Value) {
        let (Some(time_s), Some(tick)) = (v["time_s"].as_f64(), v["tick"].as_i64()) else {
            return;
        };
        let odometer = v["odometer_m"].as_f64().unwrap_or(self.base_x_m);
        let arm: Vec<[f32; 2]> = v["arm_m"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|p| {
                        Some([
                            (p.get(0)?.as_f64()? + odometer) as f32,
                            p.get(1)?.as_f64()? as f32,
                        ])
                    })
                    .collect()
            })
            .unwrap_or_default();
        let tip = arm.last().copied();
        if let (Some(tip), Some(id), Some(_)) = (tip, self.current_pass, v["sample"].as_u64())
            && let Some(trace) = self.traces.get_mut(&id)
        {
            trace.push(tip);
        }
        let joints = v["joints"].as_array().cloned().unwrap_or_default();
        for s in self.streams() {
            s.set_duration_secs("machine_time", time_s);
            s.set_time_sequence("tick", tick);
            if !arm.is_empty() {
                let _ = s.log("arm", &rerun::LineStrips2D::new([arm.clone()]));
            }
            if let Some(tip) = tip {
                let _ = s.log("tip", &rerun::Points2D::new([tip]));
            }
            for (name, j) in JOINTS.iter().zip(&joints) {
                for (key, entity) in [
                    ("reference_rad", "reference"),
                    ("measured_rad", "measured"),
                    ("command_ma", "command"),
                    ("dob_ma", "dob"),
                    ("ilc_ma", "ilc"),
                ] {
                    if let Some(x) = j[key].as_f64() {
                        let _ = s.log(format!("joints/{name}/{entity}"), &rerun::Scalars::new([x]));
                    }
                }
                let limit = control_core::VALVE_LIMIT_MA;
                let _ = s.log(
                    format!("joints/{name}/limit_max"),
                    &rerun::Scalars::new([limit]),
                );
                let _ = s.log(
                    format!("joints/{name}/limit_min"),
                    &rerun::Scalars::new([-limit]),
                );
            }
        }
    }
}
