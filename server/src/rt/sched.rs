//! Realtime scheduling of the calling thread: `SCHED_FIFO` and memory locking when the
//! process is permitted, with a warning (not an error) when it is not — the loop then
//! runs with ordinary scheduling, as ros2_control's controller manager does.
//!
//! Called once at the start of a realtime thread, before its loop; the warnings are
//! logged there, never inside a tick.

use serde::Serialize;

/// What a realtime thread asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct RtPolicy {
    /// `SCHED_FIFO` priority (1–99), `None` for ordinary scheduling.
    pub fifo_priority: Option<i32>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no page faults in the loop.
    pub lock_memory: bool,
    /// Bytes of stack touched before the loop so that it is resident.
    pub prefault_stack_bytes: usize,
}

impl RtPolicy {
    /// The control loop on the machine: FIFO priority 80, memory locked.
    pub const CONTROL: RtPolicy = RtPolicy {
        fifo_priority: Some(80),
        lock_memory: true,
        prefault_stack_bytes: 64 * 1024,
    };

    /// The virtual PLC standing in for hardware: FIFO just below the loop.
    pub const PLC: RtPolicy = RtPolicy {
        fifo_priority: Some(70),
        lock_memory: false,
        prefault_stack_bytes: 0,
    };

    /// Ordinary scheduling (simulated time, tests).
    pub const NONE: RtPolicy = RtPolicy {
        fifo_priority: None,
        lock_memory: false,
        prefault_stack_bytes: 0,
    };
}

/// What a thread got.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct RtStatus {
    /// Running under `SCHED_FIFO`.
    pub sched_fifo: bool,
    /// Memory locked.
    pub memory_locked: bool,
}

/// Applies `policy` to the calling thread; logs a warning for each part refused.
pub fn apply(policy: &RtPolicy, thread: &str) -> RtStatus {
    let mut status = RtStatus::default();
    if let Some(priority) = policy.fifo_priority {
        match set_fifo(priority) {
            Ok(()) => {
                status.sched_fifo = true;
                tracing::info!(thread, priority, "SCHED_FIFO enabled");
            }
            Err(err) => tracing::warn!(
                thread,
                priority,
                %err,
                "SCHED_FIFO not permitted; running with ordinary scheduling (deadlines may be missed under load)"
            ),
        }
    }
    if policy.lock_memory {
        use nix::sys::mman::{MlockAllFlags, mlockall};
        match mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
            Ok(()) => {
                status.memory_locked = true;
                tracing::info!(thread, "memory locked (mlockall)");
            }
            Err(err) => tracing::warn!(
                thread,
                %err,
                "mlockall not permitted; page faults may delay ticks"
            ),
        }
    }
    if policy.prefault_stack_bytes > 0 {
        prefault_stack(policy.prefault_stack_bytes);
    }
    status
}

/// Touches `bytes` of stack (at most 256 KiB) so that the loop's stack is resident.
fn prefault_stack(bytes: usize) {
    const MAX: usize = 256 * 1024;
    let mut buffer = [0u8; MAX];
    let n = bytes.min(MAX);
    for i in (0..n).step_by(4096) {
        buffer[i] = 1;
    }
    std::hint::black_box(&buffer);
}

#[allow(unsafe_code)]
fn set_fifo(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority.clamp(1, 99),
    };
    // SAFETY: `sched_setscheduler` reads `param`, a valid, initialised struct that
    // outlives the call; pid 0 is the calling thread. No memory is shared or retained.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}
