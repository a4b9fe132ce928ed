//! `excavator serve`: the service — supervisor, e-stop, SQLite history and the
//! HTTP/WebSocket API — on the simulated machine behind the virtual PLC (default) or
//! on real PLCs over SocketCAN (`--can`). And `excavator token`: access tokens.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use control_core::controller::ControllerKind;
use excavator::api::listen::{self, ConnBudget, ConnLimits};
use excavator::api::{self, AppState, routes::Defaults};
use excavator::plc::{PlcControl, VirtualMachine, VirtualRig};
use excavator::rt::clock::{Clock, RealClock, SimClock};
use excavator::rt::{PassRunner, RigConfig};
use excavator::store::{Alarms, Role, Store, Writer};
use excavator::supervisor::actor::{self, SupervisorParts};
use excavator::supervisor::machine::{
    self, LIVE_CAPACITY, Live, Machine, MachineHandle, MachineInfo, REPORT_QUEUE_CAPACITY, Report,
    SceneCache,
};
use excavator::supervisor::presence::{self, Presence, PresenceConfig};
use excavator::supervisor::transitions::NextIds;
use excavator_sim::lockstep::{MAX_TRENCH_LENGTH_M, Setup};
use serde::Deserialize;
use tokio::sync::{broadcast, mpsc};

use super::sim::load_soil;

/// Messages the stream's ring holds before a slow client is dropped.
const STREAM_CAPACITY: usize = 1024;

/// An option given on the command line wins over the config file's.
trait Merge {
    /// `self` the command line's, `file` the config file's.
    fn merge(&mut self, file: Self);
}

impl<T> Merge for Option<T> {
    fn merge(&mut self, file: Self) {
        if self.is_none() {
            *self = file;
        }
    }
}

/// A list is the file's, then the command line's.
impl<T> Merge for Vec<T> {
    fn merge(&mut self, file: Self) {
        let given = std::mem::replace(self, file);
        self.extend(given);
    }
}

/// A switch is on when either turns it on.
impl Merge for bool {
    fn merge(&mut self, file: Self) {
        *self |= file;
    }
}

/// Declares an options struct (filled by clap from the command line and by serde from
/// the config file, each field named once) and its [`Merge`], field by field.
macro_rules! options {
    ($(#[$meta:meta])* $vis:vis struct $name:ident {
        $($(#[$field_meta:meta])* $field:ident: $ty:ty,)*
    }) => {
        $(#[$meta])*
        $vis struct $name {
            $($(#[$field_meta])* $field: $ty,)*
        }

        impl Merge for $name {
            fn merge(&mut self, file: Self) {
                $(Merge::merge(&mut self.$field, file.$field);)*
            }
        }
    };
}

// `excavator serve`'s options: flags on the command line, keys in the config file
// (`--config`; every key optional, the command line wins). A flag's key is its name with
// `_` for `-`; `#[arg(skip)]` keys are the file's only, `#[serde(skip)]` flags the command
// line's only. (Plain comments: a doc comment here would become the command's help.)
options! {
    #[derive(Debug, Default, Args, Deserialize)]
    #[command(allow_negative_numbers = true)]
    #[serde(deny_unknown_fields)]
    pub struct ServeArgs {
        /// Address to listen on (port 0: any free port, printed at start).
        #[arg(long)]
        listen: Option<SocketAddr>,
        /// The SQLite database (created and migrated on start).
        #[arg(long)]
        db: Option<PathBuf>,
        /// This machine's id, stored on every trench, cut, pass and event and named by the
        /// site database (default: the hostname): 1 to 64 letters, digits, '.', '_', '-'.
        #[arg(long, value_name = "NAME")]
        machine_id: Option<String>,
        /// Replicate the history to this site database: postgres://USER@HOST:PORT/DB (the
        /// password from the config's site_db_password_file, PGPASSWORD or ~/.pgpass,
        /// never the command line). The machine digs and records without it.
        #[arg(long, value_name = "URL")]
        site_db: Option<String>,
        /// A file holding the site database's password.
        #[arg(skip)]
        site_db_password_file: Option<PathBuf>,
        /// The `site_behind` alarm rises with this many records waiting for the site
        /// database (default 1000) or the oldest waiting this many minutes (default 5).
        #[arg(skip)]
        site_alarm_records: Option<u64>,
        #[arg(skip)]
        site_alarm_minutes: Option<f64>,
        /// This machine's dashboard as the site view links to it, e.g. http://digger-7:8080.
        #[arg(skip)]
        site_dashboard_url: Option<String>,
        /// A TOML file with any of these options (the command line wins).
        #[arg(long)]
        #[serde(skip)]
        config: Option<PathBuf>,
        /// Real PLCs on this SocketCAN interface (e.g. can0) instead of the simulated machine.
        #[arg(long)]
        can: Option<String>,
        /// Simulated time at X times real time (0: as fast as possible); without it the
        /// simulated machine runs on the real clock.
        #[arg(long, value_parser = parse_speed)]
        sim_speed: Option<f64>,
        /// The simulated soil's seed.
        #[arg(long)]
        sim_seed: Option<u64>,
        /// The simulated soil: marulan, clay, rocky, homogeneous, or a TOML file.
        #[arg(long)]
        soil: Option<String>,
        /// Another Origin allowed to open the stream (repeatable), e.g. http://tablet:5173.
        #[arg(long = "allow-origin")]
        #[serde(default)]
        allow_origins: Vec<String>,
        /// The dashboard's files (default: web/dist when it exists).
        #[arg(long)]
        web: Option<PathBuf>,
        /// Stream live to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
        #[arg(long)]
        rerun_connect: Option<String>,
        /// Write one Rerun recording (.rrd) per trench, lone cut or lone pass into DIR.
        #[arg(long, value_name = "DIR")]
        rerun_save: Option<PathBuf>,
        /// Run auto cuts and trenches without an operator's heartbeat (bench use only:
        /// the status and the dashboard say presence is off).
        #[arg(long)]
        #[serde(skip)]
        no_presence: bool,
        /// Operator presence required for auto cuts and trenches (default true).
        #[arg(skip)]
        presence: Option<bool>,
        /// No operator heartbeat for this long stops an auto cut or trench, s (default 3).
        #[arg(long, value_name = "SECONDS")]
        presence_timeout_s: Option<f64>,
        /// Machine profile the controllers run with: "pc05-sim" (the tuned simulated
        /// PC05-7, the default on the simulated machine), "thesis" (Tables 3.1, 4.1, 4.2, the
        /// default with --can) or a TOML file written by `excavator tune`; shown in the
        /// status and stored with every pass.
        #[arg(long = "machine", value_name = "FILE|pc05-sim|thesis")]
        machine: Option<String>,
        /// Live-stream clients at most at once (default 256); one more is refused with 503.
        #[arg(long, value_name = "N")]
        max_stream_clients: Option<usize>,
        /// Connections open at once on the listen address (default 512); one more is
        /// closed at once.
        #[arg(long, value_name = "N")]
        max_connections: Option<usize>,
        /// Connections open at once from one peer address (default 64).
        #[arg(long, value_name = "N")]
        max_connections_per_peer: Option<usize>,
        /// A connection without a complete request head this long after it opened (or
        /// after its last answer) is closed, s (default 10).
        #[arg(skip)]
        header_read_timeout_s: Option<f64>,
        /// Audit rows of refused requests (401, 403, 429) kept: at most this many (default
        /// 10000), none older than this many days (default 30).
        #[arg(skip)]
        audit_refused_max_rows: Option<u64>,
        #[arg(skip)]
        audit_refused_max_age_days: Option<f64>,
        /// Refused requests (401, 403) a peer address may have in a burst (default 50) and
        /// a second on average (default 5) before it gets 429: behind a proxy every client
        /// is one address.
        #[arg(skip)]
        refused_burst: Option<f64>,
        #[arg(skip)]
        refused_per_second: Option<f64>,
        /// The e-stop reserve: a second listener for /healthz, the status and the e-stop
        /// only, with places of its own (default: the listen address's port + 1; port 0 when
        /// that is 0; "off": none).
        #[arg(long, value_name = "ADDR|off")]
        estop_listen: Option<String>,
        /// The reserve's own places (default 16, 4 per peer).
        #[arg(skip)]
        estop_max_connections: Option<usize>,
        #[arg(skip)]
        estop_max_connections_per_peer: Option<usize>,
        /// `[defaults]`: the form's defaults.
        #[arg(skip)]
        #[serde(default)]
        defaults: DefaultsFile,
        /// `[retention]`.
        #[command(flatten)]
        #[serde(default)]
        retention: RetentionOptions,
    }
}

/// `--sim-speed`'s value.
fn parse_speed(s: &str) -> Result<f64, String> {
    let x: f64 = s
        .parse()
        .map_err(|_| format!("--sim-speed expects a number, got {s:?}"))?;
    check_speed(x)
}

/// A simulated-time speed factor, from the command line or the config file.
fn check_speed(x: f64) -> Result<f64, String> {
    if x.is_finite() && (0.0..=10_000.0).contains(&x) {
        Ok(x)
    } else {
        Err(format!(
            "--sim-speed must be between 0 (as fast as possible) and 10000, got {x}"
        ))
    }
}

// `[retention]`: what is kept on the machine's disk, and when the disk alarms.
options! {
    #[derive(Debug, Default, Args, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct RetentionOptions {
        /// Pass samples older than this are deleted (their metrics are kept), days
        /// (default 30; config `retention.samples_days`).
        #[arg(long, value_name = "DAYS")]
        samples_days: Option<f64>,
        /// Rerun recordings are deleted oldest first past this total, GB (default 10;
        /// config `retention.recordings_max_gb`).
        #[arg(long, value_name = "GB")]
        recordings_max_gb: Option<f64>,
        /// How often the retention and the disk watch run, s (default 60).
        #[arg(skip)]
        every_s: Option<f64>,
        /// Under this free share of the disk the `disk_low` alarm rises (default 0.10).
        #[arg(skip)]
        disk_warn_free_ratio: Option<f64>,
        /// Under this free share new digging is refused, 409 `disk_low` (default 0.02).
        #[arg(skip)]
        disk_floor_free_ratio: Option<f64>,
    }
}

options! {
    /// `[defaults]`: what the dashboard's form starts with.
    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct DefaultsFile {
        controller: Option<String>,
        rms_target_m: Option<f64>,
        max_passes: Option<u32>,
        length_m: Option<f64>,
        tram_m: Option<f64>,
    }
}

/// Kernel send buffer of every connection, bytes (the kernel doubles it). Fixed rather
/// than autotuned (up to 4 MiB a connection): a stream client that stops reading backs
/// up into the service within seconds and is dropped as slow, instead of holding
/// megabytes for minutes; a dashboard on the machine's network needs far less.
const SEND_BUFFER_BYTES: u32 = 64 * 1024;

/// The listening socket; accepted connections inherit its send buffer.
fn bind(listen: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    let socket = if listen.is_ipv4() {
        tokio::net::TcpSocket::new_v4()?
    } else {
        tokio::net::TcpSocket::new_v6()?
    };
    socket.set_reuseaddr(true)?;
    socket.set_send_buffer_size(SEND_BUFFER_BYTES)?;
    socket.bind(listen)?;
    socket.listen(1024)
}

/// The general listener's and the e-stop reserve's bounds, and where the reserve
/// listens (`None`: off), from the command line and the config file.
fn listeners(
    options: &ServeArgs,
    listen: SocketAddr,
) -> anyhow::Result<(ConnLimits, Option<(SocketAddr, ConnLimits)>)> {
    let general = ConnLimits {
        max_total: options
            .max_connections
            .unwrap_or(ConnLimits::GENERAL.max_total),
        max_per_peer: options
            .max_connections_per_peer
            .unwrap_or(ConnLimits::GENERAL.max_per_peer),
        header_read_timeout: match options.header_read_timeout_s {
            None => ConnLimits::GENERAL.header_read_timeout,
            Some(s) if s.is_finite() && s > 0.0 => Duration::from_secs_f64(s),
            Some(s) => bail!("header_read_timeout_s must be a positive number, got {s}"),
        },
    };
    general.validate("").map_err(anyhow::Error::msg)?;
    let reserve = ConnLimits {
        max_total: options
            .estop_max_connections
            .unwrap_or(ConnLimits::RESERVE.max_total),
        max_per_peer: options
            .estop_max_connections_per_peer
            .unwrap_or(ConnLimits::RESERVE.max_per_peer),
        ..ConnLimits::RESERVE
    };
    reserve.validate("estop_").map_err(anyhow::Error::msg)?;
    let at = match options.estop_listen.as_deref() {
        Some("off") => None,
        Some(a) => Some(a.parse::<SocketAddr>().map_err(|e| {
            anyhow::anyhow!("estop_listen: {a:?} is not an address (IP:PORT) or \"off\": {e}")
        })?),
        None => {
            let port = match listen.port() {
                0 => 0,
                p => p.checked_add(1).context(
                    "the e-stop reserve listens on the listen port + 1 by default: give estop_listen",
                )?,
            };
            Some(SocketAddr::new(listen.ip(), port))
        }
    };
    if at.is_some_and(|a| a.port() != 0 && a == listen) {
        bail!("estop_listen must differ from listen ({listen})");
    }
    Ok((general, at.map(|a| (a, reserve))))
}

/// The retention of the refused requests' audit rows, from the config file.
fn audit_retention(options: &ServeArgs) -> anyhow::Result<excavator::store::AuditRetention> {
    let mut r = excavator::store::AuditRetention::default();
    if let Some(n) = options.audit_refused_max_rows {
        if !(1..=10_000_000).contains(&n) {
            bail!("audit_refused_max_rows must be between 1 and 10000000, got {n}");
        }
        r.max_rows = n;
    }
    if let Some(d) = options.audit_refused_max_age_days {
        if !(d.is_finite() && d > 0.0 && d <= 3650.0) {
            bail!("audit_refused_max_age_days must be more than 0 and at most 3650, got {d}");
        }
        r.max_age = Duration::from_secs_f64(d * 86_400.0);
    }
    Ok(r)
}

/// The storage retention from the command line and the config file (the command line
/// wins).
fn retention(options: &ServeArgs) -> anyhow::Result<excavator::store::retention::Retention> {
    let d = excavator::store::retention::Retention::default();
    let r = &options.retention;
    Ok(excavator::store::retention::Retention::from_config(
        r.samples_days
            .unwrap_or(d.samples_max_age.as_secs_f64() / 86_400.0),
        r.recordings_max_gb
            .unwrap_or(d.recordings_max_bytes as f64 / 1e9),
        r.every_s.unwrap_or(d.every.as_secs_f64()),
        r.disk_warn_free_ratio.unwrap_or(d.disk_warn_free_ratio),
        r.disk_floor_free_ratio.unwrap_or(d.disk_floor_free_ratio),
    )?)
}

/// The refused requests' bucket per peer, from the config file.
fn refusal_limits(options: &ServeArgs) -> anyhow::Result<excavator::api::refusals::Limits> {
    let mut limits = excavator::api::refusals::Limits::default();
    if let Some(b) = options.refused_burst {
        if !(b.is_finite() && (1.0..=1e9).contains(&b)) {
            bail!("refused_burst must be between 1 and 1000000000, got {b}");
        }
        limits.burst = b;
    }
    if let Some(r) = options.refused_per_second {
        if !(r.is_finite() && r > 0.0 && r <= 1e9) {
            bail!("refused_per_second must be more than 0 and at most 1000000000, got {r}");
        }
        limits.per_second = r;
    }
    Ok(limits)
}

/// The site database to replicate to, if any: how to reach it and how to ship.
fn site_config(
    options: &ServeArgs,
) -> anyhow::Result<Option<(String, excavator_site::ship::ShipConfig)>> {
    let Some(url) = options.site_db.clone() else {
        return Ok(None);
    };
    let mut ship = excavator_site::ship::ShipConfig::default();
    if let Some(n) = options.site_alarm_records {
        if n == 0 {
            bail!("site_alarm_records must be at least 1, got 0");
        }
        ship.alarm_records = n;
    }
    if let Some(m) = options.site_alarm_minutes {
        if !(m.is_finite() && m > 0.0 && m <= 7.0 * 24.0 * 60.0) {
            bail!("site_alarm_minutes must be more than 0 and at most a week, got {m}");
        }
        ship.alarm_age = Duration::from_secs_f64(m * 60.0);
    }
    if let Some(u) = &options.site_dashboard_url
        && !(u.starts_with("http://") || u.starts_with("https://"))
    {
        bail!("site_dashboard_url must be an http:// or https:// URL, got {u:?}");
    }
    Ok(Some((url, ship)))
}

/// The presence rule from the command line and the config file (the command line wins).
fn presence_config(options: &ServeArgs) -> anyhow::Result<PresenceConfig> {
    let required = !options.no_presence && options.presence.unwrap_or(true);
    let timeout = match options.presence_timeout_s {
        None => presence::DEFAULT_TIMEOUT,
        Some(s) if s.is_finite() && (0.5..=60.0).contains(&s) => Duration::from_secs_f64(s),
        Some(s) => bail!(
            "the presence timeout must be between 0.5 and 60 s (heartbeats come every {} s), got {s}",
            presence::HEARTBEAT_EVERY.as_secs_f64()
        ),
    };
    Ok(PresenceConfig { required, timeout })
}

fn read_config(path: &Path) -> anyhow::Result<ServeArgs> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the config file {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("parsing the config file {}", path.display()))
}

fn defaults(file: &DefaultsFile) -> anyhow::Result<Defaults> {
    let mut d = Defaults::default();
    if let Some(c) = &file.controller {
        d.controller = c
            .parse::<ControllerKind>()
            .map_err(|e| anyhow::anyhow!("config defaults.controller: {e}"))?;
    }
    let positive = |name: &str, v: Option<f64>, current: f64| -> anyhow::Result<f64> {
        match v {
            None => Ok(current),
            Some(x) if x.is_finite() && x > 0.0 => Ok(x),
            Some(x) => bail!("config defaults.{name} must be a positive number, got {x}"),
        }
    };
    d.rms_target_m = positive("rms_target_m", file.rms_target_m, d.rms_target_m)?;
    d.length_m = positive("length_m", file.length_m, d.length_m)?;
    d.tram_m = positive("tram_m", file.tram_m, d.tram_m)?;
    if let Some(n) = file.max_passes {
        if !(1..=api::routes::MAX_PASSES_API).contains(&n) {
            bail!("config defaults.max_passes must be between 1 and 100, got {n}");
        }
        d.max_passes = n;
    }
    Ok(d)
}

pub fn run(mut options: ServeArgs) -> anyhow::Result<()> {
    if let Some(path) = options.config.clone() {
        options.merge(read_config(&path)?);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("service")
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(serve(options))
}

async fn serve(options: ServeArgs) -> anyhow::Result<()> {
    let listen = options
        .listen
        .unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 8080)));
    let db = options
        .db
        .clone()
        .unwrap_or_else(|| PathBuf::from("excavator.db"));
    if let Some(dir) = db.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        bail!(
            "--db {}: directory {} does not exist",
            db.display(),
            dir.display()
        );
    }
    let machine_id = options
        .machine_id
        .clone()
        .unwrap_or_else(excavator::store::default_machine_id);
    excavator::store::check_machine_id(&machine_id).context("--machine-id")?;
    let can = options.can.clone();
    let sim_speed = options
        .sim_speed
        .map(check_speed)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    if can.is_some() && sim_speed.is_some() {
        bail!("--sim-speed runs the simulated machine; it cannot be used with --can");
    }
    let seed = options.sim_seed.unwrap_or(1);
    let soil_name = options.soil.clone().unwrap_or_else(|| "marulan".to_owned());
    let defaults = defaults(&options.defaults)?;
    // A real machine's trench may be longer than the simulated ground.
    let max_trench_length_m = if can.is_some() {
        MAX_TRENCH_LENGTH_M.max(100.0)
    } else {
        MAX_TRENCH_LENGTH_M
    };
    // Every cut of the service is the thesis's (`Setup::thesis` below).
    let cut_length_m = control_core::trajectory::CutSpec::default().length_m;
    api::routes::check_defaults(&defaults, max_trench_length_m, cut_length_m)
        .map_err(|e| anyhow::anyhow!("config defaults.{e}"))?;
    let presence = presence_config(&options)?;
    let site = site_config(&options)?;
    let site_options = match &site {
        Some((url, _)) => Some(
            excavator_site::connect_options(url, options.site_db_password_file.as_deref())
                .context("--site-db")?,
        ),
        None => None,
    };
    let (general_limits, reserve) = listeners(&options, listen)?;
    let max_stream_clients = options
        .max_stream_clients
        .unwrap_or(api::stream::DEFAULT_MAX_CLIENTS);
    if !(1..=api::stream::MAX_CLIENTS_LIMIT).contains(&max_stream_clients) {
        bail!(
            "max_stream_clients must be between 1 and {}, got {max_stream_clients}",
            api::stream::MAX_CLIENTS_LIMIT
        );
    }
    if max_stream_clients > general_limits.max_total {
        bail!(
            "max_stream_clients ({max_stream_clients}) must not exceed max_connections ({}): each stream client holds a connection",
            general_limits.max_total
        );
    }
    let allowed_origins = options.allow_origins.clone();

    // Every input is checked before anything touches the disk.
    let soil = load_soil(&soil_name)?;
    let profile_name = options
        .machine
        .clone()
        .unwrap_or_else(|| excavator::profile::default_machine(can.is_some()).to_owned());
    let profile = excavator::profile::load_machine(&profile_name)?;
    let metrics = excavator::telemetry::install().context("installing the metrics recorder")?;

    // The history: open, migrate, repair what a killed process left.
    let store = Store::open(&db)
        .await
        .with_context(|| format!("opening the database {}", db.display()))?
        .with_machine_id(&machine_id)?;
    let claimed = store.claim_rows().await?;
    if claimed.iter().any(|&n| n > 0) {
        tracing::info!(
            machine_id,
            trenches = claimed[0],
            cuts = claimed[1],
            passes = claimed[2],
            events = claimed[3],
            "records stored before machine ids existed now carry this machine's id"
        );
    }
    let recovery = store.recover().await?;
    let max = store.max_ids().await?;
    let (stream_tx, _) = broadcast::channel(STREAM_CAPACITY);
    // Every alarm raised or cleared reaches the dashboards, whatever raised it.
    let alarms = Alarms::default();
    alarms.announce_to(stream_tx.clone());
    // Subscribed before the machine starts, so it sees the scene and every pass.
    let rerun_save = options.rerun_save.clone();
    let recorder = excavator::recording::start(
        excavator::recording::RecordingConfig {
            connect: options.rerun_connect.clone(),
            save_dir: rerun_save.clone(),
        },
        &stream_tx,
    )?;
    // The site database, when there is one: its schema checked now if it answers (a
    // schema this binary cannot use stops the start with an error naming it), else
    // the machine digs and the shipping task connects when the site comes back.
    let site_db = match (&site, site_options) {
        (Some((url, _)), Some(options)) => {
            let db = excavator_site::SiteDb::lazy(options, 2);
            match tokio::time::timeout(Duration::from_secs(5), db.migrate()).await {
                Ok(Ok(())) => {
                    tracing::info!(site_db = %excavator_site::redacted(url), "site database ready")
                }
                Ok(Err(err)) if err.is_fatal() => {
                    bail!("the site database {}: {err}", excavator_site::redacted(url))
                }
                Ok(Err(err)) => tracing::warn!(%err, site_db = %excavator_site::redacted(url),
                    "the site database does not answer; the history waits in the outbox"),
                Err(_) => tracing::warn!(site_db = %excavator_site::redacted(url),
                    "the site database did not answer within 5 s; the history waits in the outbox"),
            }
            Some(db)
        }
        _ => None,
    };
    let (writer, writes) = Writer::new(store.clone(), alarms.clone());
    let writer = writer
        .audit_retention(audit_retention(&options)?)
        .outbox_bounds(excavator::store::OutboxBounds::default(), site_db.is_some());
    let mut writer_task = tokio::spawn(writer.announce_to(stream_tx.clone()).run());
    // The retention and the disk watch: their own task, never on the writer's path.
    let housekeeper = tokio::spawn(
        excavator::store::retention::Housekeeper {
            store: store.clone(),
            alarms: alarms.clone(),
            retention: retention(&options)?,
            db: db.clone(),
            recordings: rerun_save.clone(),
            site_linked: site_db.is_some(),
        }
        .run(),
    );
    if recovery.passes + recovery.cuts + recovery.trenches > 0 {
        writes.push(excavator::store::WriteOp::Event {
            at: excavator::store::now_rfc3339(),
            kind: excavator::store::EventKind::Restart,
            message: format!(
                "the previous run ended without a shutdown: {} passes, {} cuts and {} trenches marked aborted (restart)",
                recovery.passes, recovery.cuts, recovery.trenches
            ),
            details: serde_json::json!({"passes": recovery.passes, "cuts": recovery.cuts, "trenches": recovery.trenches}),
            trench_id: None,
            cut_id: None,
            pass_id: None,
        });
    }
    let first_token = if store.has_tokens().await? {
        None
    } else {
        Some(
            store
                .create_token("first operator", Role::Operator)
                .await?
                .1,
        )
    };

    // The machine.
    let mut setup = Setup::thesis(defaults.controller, seed);
    setup.soil = soil;
    (setup.controller, setup.q_filter) =
        excavator::profile::pass_parameters(&profile, defaults.controller);
    debug_assert_eq!(setup.cut.length_m, cut_length_m);
    let geometry = setup.machine.geometry;
    let surface_y_m = setup.cut.surface_y_m;
    let (reports_tx, reports_rx) = mpsc::channel(REPORT_QUEUE_CAPACITY);
    let (live_tx, mut live_rx) = broadcast::channel(LIVE_CAPACITY);
    let scene = Arc::new(std::sync::Mutex::new(api::SceneCache::default()));
    let parts = MachineParts {
        reports: reports_tx,
        live: live_tx,
        scene: Arc::clone(&scene),
    };
    // The bus: real PLCs on SocketCAN, or the simulated machine behind the virtual PLC.
    let (machine, sim_faults) = match &can {
        Some(iface) => {
            let config = RigConfig::new(
                setup.pass(),
                control_core::sensors::EncoderCalibration::default(),
            );
            (start_can(iface, config, parts).await?, None)
        }
        None => {
            let virtual_machine = VirtualMachine::of(&setup, &soil_name);
            let config = virtual_machine.rig_config(&setup);
            let (machine, plc) = start_virtual(virtual_machine, sim_speed, config, parts).await?;
            // The API is handed the virtual PLC's controls as the interface it knows.
            let controls: Arc<dyn excavator_protocol::sim::SimControl> = plc;
            (machine, Some(controls))
        }
    };
    let transport = machine.transport.clone();

    tracing::info!(profile = %profile_name, machine = %profile.machine, date = %profile.date, "machine profile");
    let (supervisor, supervisor_task) = actor::spawn(SupervisorParts {
        profile: actor::ProfileView {
            name: profile_name.clone(),
            machine: profile.machine.clone(),
            date: profile.date.clone(),
            source: profile.source.clone(),
        },
        machine,
        reports: reports_rx,
        writes: writes.clone(),
        alarms: alarms.clone(),
        stream: stream_tx.clone(),
        geometry,
        surface_y_m,
        ids: NextIds {
            trench: max.trench,
            cut: max.cut,
            pass: max.pass,
            // Above every latch of earlier runs (each stored at least one event).
            latch: u64::try_from(max.event).unwrap_or(0),
        },
        // The simulated ground strip: the boom foot from 10 m behind its start (a
        // trench of MAX_TRENCH_LENGTH_M) to 1.5 m ahead (the cut reaches 2.4 m ahead of
        // it; the strip ends 4 m ahead).
        travel_range_m: if can.is_some() {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            (-MAX_TRENCH_LENGTH_M, 1.5)
        },
        presence: Arc::new(Presence::new(presence)),
        machine_id: machine_id.clone(),
    });
    if presence.required {
        tracing::info!(
            timeout_s = presence.timeout.as_secs_f64(),
            "operator presence required for auto cuts and trenches"
        );
    } else {
        tracing::warn!(
            "operator presence is OFF (--no-presence): auto cuts and trenches run without an operator's heartbeat"
        );
    }
    // Live frames to the stream, serialised once, and only while someone receives the
    // stream (the machine thread keeps the latest scene and terrain for clients that
    // connect later).
    {
        let stream = stream_tx.clone();
        tokio::spawn(async move {
            loop {
                match live_rx.recv().await {
                    // Nobody to send it to (no stream client, no recorder): at
                    // `--sim-speed 0` a trench makes thousands of frames a second.
                    Ok(_) if stream.receiver_count() == 0 => {}
                    Ok(live) => {
                        let text: excavator::supervisor::actor::StreamText =
                            Arc::from(serde_json::to_string(&live).unwrap_or_default());
                        let _ = stream.send(text);
                    }
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => break,
                }
            }
        });
    }

    let state_alarms = alarms.clone();
    let state = AppState {
        store: store.clone(),
        writes: writes.clone(),
        supervisor: supervisor.clone(),
        alarms,
        stream: stream_tx.clone(),
        stream_stats: Arc::new(api::stream::StreamStats::with_max_clients(
            max_stream_clients,
        )),
        tokens: api::auth::TokenWatch::start(store.clone()),
        refusals: Arc::new(excavator::api::refusals::RefusalLimiter::new(
            refusal_limits(&options)?,
        )),
        defaults,
        max_trench_length_m,
        cut_length_m,
        allowed_origins: Arc::new(allowed_origins),
        scene,
        metrics: Some(metrics),
        sim_faults,
        recordings: rerun_save,
    };
    let reserve_router = api::reserve_router(state.clone());
    let (api_router, _) = api::router(state);
    let web = options
        .web
        .clone()
        .or_else(|| Some(PathBuf::from("web/dist")).filter(|p| p.is_dir()));
    let app = api::with_dashboard(api_router, web.as_deref());
    let listener = bind(listen).with_context(|| format!("listening on {listen}"))?;
    let addr = listener.local_addr()?;
    let reserve = match reserve {
        Some((at, limits)) => {
            let l = bind(at)
                .with_context(|| format!("listening on {at} (the e-stop reserve, estop_listen)"))?;
            let reserve_addr = l.local_addr()?;
            eprintln!(
                "excavator serve: the e-stop reserve (/healthz, status, e-stop) on http://{reserve_addr} ({} connections, {} per peer)",
                limits.max_total, limits.max_per_peer
            );
            println!("e-stop reserve on http://{reserve_addr}");
            Some((l, limits))
        }
        None => {
            tracing::warn!(
                "the e-stop reserve is off (estop_listen = \"off\"): a flood of connections can hold the e-stop out"
            );
            None
        }
    };
    eprintln!(
        "excavator serve: listening on http://{addr} (machine {machine_id}, {transport}{}; machine profile {profile_name}; database {}); the machine is latched until an operator resets it",
        match sim_speed {
            Some(0.0) => ", simulated time as fast as possible".to_owned(),
            Some(x) => format!(", simulated time at {x}x"),
            None => String::new(),
        },
        db.display()
    );
    println!("listening on http://{addr}");
    if let Some(token) = first_token {
        let host = if addr.ip().is_unspecified() {
            "localhost".to_owned()
        } else {
            addr.ip().to_string()
        };
        let url = format!("http://{host}:{}/?token={token}", addr.port());
        announce_first_token(&url, &db)?;
    }

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let shipper = match (site_db, &site) {
        (Some(db), Some((_, config))) => {
            let shipper = excavator_site::ship::Shipper::new(
                store.clone(),
                db.clone(),
                writes.clone(),
                state_alarms.clone(),
                *config,
            )
            .dashboard_url(options.site_dashboard_url.clone());
            Some((tokio::spawn(shipper.run(stop_rx.clone())), db))
        }
        _ => None,
    };
    let general = tokio::spawn(listen::serve(
        "general",
        listener,
        app,
        ConnBudget::new(general_limits),
        stop_rx.clone(),
    ));
    let reserve = reserve.map(|(l, limits)| {
        tokio::spawn(listen::serve(
            "estop",
            l,
            reserve_router,
            ConnBudget::new(limits),
            stop_rx,
        ))
    });
    shutdown_signal().await;
    eprintln!("excavator serve: shutting down (e-stop, valves neutral, records closed)");
    supervisor.shutdown().await;
    let _ = stream_tx.send(excavator::protocol::StreamMessage::Shutdown.text());
    let _ = stop_tx.send(true);
    // WebSocket clients may hold the server open: give them a moment, not forever.
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), async move {
        if let Ok(served) = general.await {
            served.closed().await;
        }
        if let Some(reserve) = reserve
            && let Ok(served) = reserve.await
        {
            served.closed().await;
        }
    })
    .await;
    let _ = supervisor_task.await;
    housekeeper.abort();
    // The shipping task stops between batches (a batch in flight commits or not: the
    // site database keeps where it was, the next start goes on from there).
    if let Some((task, db)) = shipper {
        let _ = tokio::time::timeout(std::time::Duration::from_secs(2), task).await;
        let _ = tokio::time::timeout(std::time::Duration::from_secs(2), db.close()).await;
    }
    // What is still queued gets a moment more; a database that has not taken it by now
    // (locked, full, failing) is not waited for: say what was not stored, and stop.
    let flushed = tokio::time::timeout(std::time::Duration::from_secs(2), writes.flush())
        .await
        .is_ok();
    let queued = writes.depth();
    drop(writes);
    drop(supervisor);
    if tokio::time::timeout(std::time::Duration::from_secs(2), &mut writer_task)
        .await
        .is_err()
    {
        writer_task.abort();
    }
    if !flushed {
        tracing::error!(
            queued,
            "the database did not take the last records in time; they were not stored"
        );
        eprintln!(
            "excavator serve: the database did not take the last records in time (locked, full or failing): what was still queued was not stored, and the next start marks an unfinished pass aborted (restart)"
        );
    }
    // A connection still waiting on a locked file is not waited for either.
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), store.close()).await;
    // The recorder stops at the stream's `shutdown` message, its files complete.
    if let Some(recorder) = recorder {
        let _ = tokio::task::spawn_blocking(move || recorder.join()).await;
    }
    eprintln!("excavator serve: stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
}

#[derive(Debug, Args)]
pub struct TokenArgs {
    #[command(subcommand)]
    command: TokenCommand,
}

#[derive(Debug, Subcommand)]
enum TokenCommand {
    /// Creates a token and prints it as the last line (shown once; stored hashed).
    Create {
        /// The service's database.
        #[arg(long)]
        db: PathBuf,
        /// viewer (read, stream, e-stop), operator (+ commands, reset) or manager
        /// (+ tokens, configuration).
        #[arg(long, value_parser = parse_role)]
        role: Role,
        /// A name for the audit log (who holds it).
        #[arg(long, default_value = "unnamed")]
        name: String,
    },
    /// Lists the tokens (never their secrets).
    List {
        #[arg(long)]
        db: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Revokes a token by id or name.
    Revoke {
        #[arg(long)]
        db: PathBuf,
        /// The token's id or name.
        token: String,
    },
}

fn parse_role(s: &str) -> Result<Role, String> {
    s.parse()
        .map_err(|e: excavator::store::StoreError| e.to_string())
}

/// An audit row for a token command of the command line (docs/service.md: every command,
/// refused ones too, with who and from where): who is the system user, the route is the
/// command. It is written at once (the CLI is not the service, whose rows go through
/// its writer); failing to write it is said, never hidden, but does not undo the command.
async fn audit_cli(store: &Store, command: &str, status: u16, message: String) {
    // The process's real user (the environment's names are only claims, kept beside it).
    let uid = nix::unistd::getuid();
    let name = nix::unistd::User::from_uid(uid)
        .ok()
        .flatten()
        .map_or_else(|| "?".to_owned(), |u| u.name);
    let mut user = format!("{name} (uid {uid})");
    if let Ok(by) = std::env::var("SUDO_USER") {
        user.push_str(&format!(", through sudo by {by:?}"));
    }
    let op = excavator::store::WriteOp::Audit {
        token_id: None,
        token_name: None,
        role: None,
        peer: Some(format!("command line, user {user}")),
        method: "CLI".to_owned(),
        route: command.to_owned(),
        path: None,
        status,
        message: Some(message),
    };
    if let Err(err) = store.write_now(&op).await {
        eprintln!("warning: the audit log did not record this command: {err}");
    }
}

pub fn token(args: TokenArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let db = match &args.command {
            TokenCommand::Create { db, .. }
            | TokenCommand::List { db, .. }
            | TokenCommand::Revoke { db, .. } => db.clone(),
        };
        if !db.exists() {
            bail!(
                "no database at {} (start `excavator serve --db {}` once to create it)",
                db.display(),
                db.display()
            );
        }
        let store = Store::open(&db)
            .await
            .with_context(|| format!("opening {}", db.display()))?;
        match args.command {
            TokenCommand::Create { role, name, .. } => {
                let created = store.create_token(&name, role).await;
                let (status, message) = match &created {
                    Ok((id, _)) => (201, format!("created {role} token {id} {:?}", name.trim())),
                    Err(err) => (422, err.to_string()),
                };
                audit_cli(&store, "excavator token create", status, message).await;
                let (id, token) = created?;
                eprintln!("created {role} token {id} ({name}); it is shown only once:");
                println!("{token}");
            }
            TokenCommand::List { json, .. } => {
                let tokens = store.list_tokens().await?;
                if json {
                    super::print_json(&tokens)?;
                } else {
                    for t in tokens {
                        println!(
                            "{:>4}  {:<8}  {:<24}  created {}{}",
                            t.id,
                            t.role.as_str(),
                            excavator::store::escape_control(&t.name),
                            t.created_at,
                            t.revoked_at
                                .map_or(String::new(), |r| format!(", revoked {r}"))
                        );
                    }
                }
            }
            TokenCommand::Revoke { token, .. } => {
                let revoked = store.revoke_token(&token).await;
                let (status, message) = match &revoked {
                    Ok(true) => (204, format!("revoked token {token:?}")),
                    Ok(false) => (404, format!("no active token with id or name {token:?}")),
                    Err(err) => (409, err.to_string()),
                };
                audit_cli(&store, "excavator token revoke", status, message.clone()).await;
                if !revoked? {
                    bail!("{message}");
                }
                println!("revoked {token}");
            }
        }
        store.close().await;
        Ok(())
    })
}

/// Where the first start's operator URL goes when stdout is no terminal: beside the
/// database, readable by the service's user alone.
pub const FIRST_TOKEN_FILE: &str = "first-token.url";

/// Tells the person starting the service for the first time how to open the dashboard.
/// On a terminal the URL itself; otherwise (the journal under systemd, a pipe) only
/// where to find it, so the token never reaches a log.
fn announce_first_token(url: &str, db: &Path) -> anyhow::Result<()> {
    use std::io::{IsTerminal, Write};
    if std::io::stdout().is_terminal() {
        println!("first start: an operator token was created; open the dashboard with\n{url}");
        return Ok(());
    }
    let path = db
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .join(FIRST_TOKEN_FILE);
    let mut file = {
        use std::os::unix::fs::OpenOptionsExt;
        std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&path)
            .with_context(|| format!("writing the first operator URL to {}", path.display()))?
    };
    writeln!(file, "{url}")
        .with_context(|| format!("writing the first operator URL to {}", path.display()))?;
    println!(
        "first start: an operator token was created; its dashboard URL is in {} (readable by this user only; delete the file once used)",
        path.display()
    );
    Ok(())
}

/// What the machine thread reports to and publishes for the rest of the service.
struct MachineParts {
    reports: mpsc::Sender<Report>,
    live: broadcast::Sender<Live>,
    scene: Arc<std::sync::Mutex<SceneCache>>,
}

/// Real PLCs on SocketCAN `iface`, on the real clock.
async fn start_can(
    iface: &str,
    config: RigConfig,
    parts: MachineParts,
) -> anyhow::Result<MachineHandle> {
    let clock = RealClock::new()?;
    let info = MachineInfo {
        transport: format!("SocketCAN {iface}"),
        sim_speed: None,
        realtime: Some(clock),
    };
    let iface = iface.to_owned();
    let open = move |config| {
        let bus = excavator::can::SocketCanBus::open(&iface)
            .map_err(|e| anyhow::anyhow!("--can {iface}: {e}"))?;
        Ok(excavator::rt::Rig::start(config, clock, bus, None)?)
    };
    machine::start(info, open, config, parts.reports, parts.live, parts.scene).await
}

/// The simulated excavator behind the virtual PLC, at `speed`× real time on simulated
/// time (0: as fast as possible), or on the real clock (`None`); with the PLC's buttons
/// and fault injection, for the API's `/sim` routes.
async fn start_virtual(
    virtual_machine: VirtualMachine,
    speed: Option<f64>,
    config: RigConfig,
    parts: MachineParts,
) -> anyhow::Result<(MachineHandle, Arc<PlcControl>)> {
    async fn on<C: Clock + Send + 'static>(
        info: MachineInfo,
        clock: C,
        virtual_machine: VirtualMachine,
        config: RigConfig,
        parts: MachineParts,
    ) -> anyhow::Result<(MachineHandle, Arc<PlcControl>)> {
        let plc = Arc::new(std::sync::OnceLock::new());
        let set = Arc::clone(&plc);
        let open = move |config| {
            let rig = VirtualRig::start(config, virtual_machine, clock)?;
            let _ = set.set(Arc::clone(rig.plc_control()));
            Ok(Simulated(rig))
        };
        let handle =
            machine::start(info, open, config, parts.reports, parts.live, parts.scene).await?;
        // Set before the machine thread reported its machine running.
        let plc = plc
            .get()
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("the virtual PLC did not start"))?;
        Ok((handle, plc))
    }
    let transport = "virtual PLC".to_owned();
    match speed {
        Some(speed) => {
            let info = MachineInfo {
                transport,
                sim_speed: Some(speed),
                realtime: None,
            };
            on(info, SimClock::new(speed)?, virtual_machine, config, parts).await
        }
        None => {
            let clock = RealClock::new()?;
            let info = MachineInfo {
                transport,
                sim_speed: None,
                realtime: Some(clock),
            };
            on(info, clock, virtual_machine, config, parts).await
        }
    }
}

/// The virtual PLC's rig as the supervisor's [`Machine`].
struct Simulated<C: Clock + 'static>(VirtualRig<C>);

impl<C: Clock + 'static> Machine for Simulated<C> {
    type Clock = C;
    fn runner(&mut self) -> &mut PassRunner<C> {
        self.0.runner()
    }
    fn stop(self) {
        if let Err(err) = self.0.finish() {
            tracing::error!(%err, "stopping the virtual machine");
        }
    }
}
