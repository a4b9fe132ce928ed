//! Injected clocks for the realtime loop, the virtual PLC and their supervisor.
//!
//! Everything that waits for time goes through [`Clock`]: `now_ns` and an absolute
//! `sleep_until`. Two implementations run the *same* loop code:
//!
//! - [`RealClock`]: `CLOCK_MONOTONIC` and `clock_nanosleep(TIMER_ABSTIME)`, the clock of
//!   the machine.
//! - [`SimClock`]: simulated time shared by a fixed set of *participants* (one handle
//!   per thread: loop, PLC, supervisor). Time only advances when every participant is
//!   asleep, and then straight to the earliest deadline: a discrete-event clock. Work
//!   done between two sleeps takes no simulated time, so the order of events depends
//!   only on the deadlines — never on the OS scheduler — and a run is deterministic.
//!   With a speed factor `X > 0` an advance to simulated time `t` also waits until
//!   `t / X` of real time has passed since the clock was made (X× real time, best
//!   effort); `X = 0` runs as fast as the CPU allows (lockstep).
//!
//! A [`SimClock`] also takes *inline* participants ([`Clock::attach`]): a [`Periodic`]
//! task with no thread of its own, run by whichever participant's sleep reaches its
//! deadline, at that simulated time, while every other participant sleeps — exactly when
//! its own thread would have run it. The virtual PLC and the control loop run so on a
//! simulated clock: the order of events is the same as with a thread each, so the results
//! are bit for bit the same, without a thread hand-off (a futex wake and a context switch,
//! tens of µs on a VM) at each of their wake-ups.
//!
//! Architecture invariant: a [`SimClock`] participant must only ever block in
//! `sleep_until`; a thread that blocks on anything else (a join, a channel) while it
//! holds a participant stops simulated time for everyone. Drop the handle first.
//! Participants are made before the threads start ([`Clock::participant`]), so that
//! no thread can advance time before the others have joined.

use std::fmt;
use std::sync::PoisonError;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_nanosleep};
use thiserror::Error;

use crate::sched::{self, RtPolicy, RtStatus};
use crate::sync::{Arc, Condvar, Mutex, MutexGuard};

/// Nanoseconds per second.
pub const NS_PER_S: u64 = 1_000_000_000;
/// Nanoseconds per microsecond.
pub const NS_PER_US: u64 = 1_000;

/// A monotonic clock with absolute sleeps. Times are nanoseconds since the clock's
/// own zero (the moment it was made).
pub trait Clock: Send + fmt::Debug {
    /// Now, ns since the clock's zero.
    fn now_ns(&self) -> u64;
    /// Sleeps until `deadline_ns` (absolute); returns the time woken, which is never
    /// before the deadline (a deadline already passed returns at once). Never returns
    /// early, whatever wakes the thread (a signal, a spurious wake-up).
    fn sleep_until(&mut self, deadline_ns: u64) -> u64;
    /// Another handle on the same time base, for another thread.
    fn participant(&self) -> Self
    where
        Self: Sized;
    /// Whether the time is simulated (no realtime scheduling is worth asking for).
    fn is_simulated(&self) -> bool;
    /// Unix time of the clock's zero, µs (for log timestamps): the wall clock when a
    /// [`RealClock`] was made, 0 for simulated time (so that logs are reproducible).
    fn unix_epoch_us(&self) -> u64;
    /// Runs `task` as an inline participant of this clock (the module doc), or gives it
    /// back when the clock cannot: then it needs a thread of its own ([`drive`]). Only a
    /// simulated clock can; the real one gives every task back.
    fn attach(&self, task: Box<dyn Periodic>) -> Result<(), Box<dyn Periodic>> {
        Err(task)
    }
}

/// Work that wakes at deadlines of a clock and does a bounded piece of work each time: the
/// body of a periodic thread (the control loop, the virtual PLC) without the thread, so that
/// a simulated clock can run it inline ([`Clock::attach`]) and [`drive`] on a thread.
pub trait Periodic: Send {
    /// The deadline it sleeps to next, ns on the clock.
    fn next_deadline_ns(&self) -> u64;
    /// Woken at `woke_ns` (never before its deadline): does its work; `false` when it has
    /// seen its stop request and is done (it is not woken again).
    fn wake(&mut self, woke_ns: u64) -> bool;
    /// Done (stopped, or the clock it was attached to ended): hands over what it reports.
    /// `rt` is the realtime scheduling its thread got ([`drive`]), the default inline.
    fn finish(self: Box<Self>, rt: RtStatus);
}

/// The deadlines of a periodic task: the next one, and the period after it. A task woken
/// late skips the periods it slept through ([`deadline_after_wake`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cadence {
    /// The next deadline, ns on the clock.
    pub deadline_ns: u64,
    /// The period, ns (at least 1).
    pub period_ns: u64,
}

impl Cadence {
    /// Every `period_ns` at `phase_ns` within the period, from the first such time after
    /// `now_ns`.
    pub fn after(now_ns: u64, period_ns: u64, phase_ns: u64) -> Self {
        let period_ns = period_ns.max(1);
        Self {
            deadline_ns: next_deadline_after(now_ns, period_ns, phase_ns),
            period_ns,
        }
    }

    /// Woken at `woke_ns` for the current deadline: how late, and on to the next one.
    pub fn woke(&mut self, woke_ns: u64) -> u64 {
        let lateness_ns = woke_ns.saturating_sub(self.deadline_ns);
        self.deadline_ns = deadline_after_wake(self.deadline_ns, woke_ns, self.period_ns);
        lateness_ns
    }
}

/// Runs `task` on the calling thread with its own participant `clock` until it is done,
/// asking for realtime scheduling `policy` (as thread `name`) first when the clock is
/// real.
pub fn drive<C: Clock>(mut task: Box<dyn Periodic>, mut clock: C, policy: &RtPolicy, name: &str) {
    let rt = if clock.is_simulated() {
        RtStatus::default()
    } else {
        sched::apply(policy, name)
    };
    loop {
        let woke = clock.sleep_until(task.next_deadline_ns());
        if !task.wake(woke) {
            break;
        }
    }
    // Leave the clock before reporting: the others go on without this participant.
    drop(clock);
    task.finish(rt);
}

/// The first time `phase_ns + k · period_ns` (k ≥ 0) strictly after `now_ns`.
pub fn next_deadline_after(now_ns: u64, period_ns: u64, phase_ns: u64) -> u64 {
    let period_ns = period_ns.max(1);
    if now_ns < phase_ns {
        return phase_ns;
    }
    let k = (now_ns - phase_ns) / period_ns + 1;
    phase_ns + k * period_ns
}

/// The deadline after a wake-up at `woke_ns` for `deadline_ns`, on the same grid of
/// `period_ns`: the next one strictly after the wake-up, so that periods slept through
/// are skipped, never run late one after another. Every periodic thread (the control
/// loop, the virtual PLC, the load test's probe) advances by this rule.
pub fn deadline_after_wake(deadline_ns: u64, woke_ns: u64, period_ns: u64) -> u64 {
    let period_ns = period_ns.max(1);
    deadline_ns + (woke_ns.saturating_sub(deadline_ns) / period_ns + 1) * period_ns
}

/// The clock could not be read.
#[derive(Debug, Error)]
#[error("cannot read CLOCK_MONOTONIC: {0}")]
pub struct ClockError(#[from] nix::Error);

fn monotonic_ns() -> Result<u64, ClockError> {
    let t = nix::time::clock_gettime(ClockId::CLOCK_MONOTONIC)?;
    Ok(timespec_ns(&t))
}

fn timespec_ns(t: &TimeSpec) -> u64 {
    let secs = u64::try_from(t.tv_sec()).unwrap_or(0);
    let nanos = u64::try_from(t.tv_nsec()).unwrap_or(0);
    secs.saturating_mul(NS_PER_S).saturating_add(nanos)
}

fn ns_timespec(ns: u64) -> TimeSpec {
    let secs = i64::try_from(ns / NS_PER_S).unwrap_or(i64::MAX);
    // Below 1e9: always fits.
    let nanos = (ns % NS_PER_S) as i64;
    TimeSpec::new(secs, nanos)
}

/// The machine's clock: `CLOCK_MONOTONIC`, absolute sleeps with `clock_nanosleep`.
#[derive(Clone, Copy, Debug)]
pub struct RealClock {
    epoch_ns: u64,
    unix_epoch_us: u64,
}

impl RealClock {
    /// A clock whose zero is now.
    pub fn new() -> Result<Self, ClockError> {
        let epoch_ns = monotonic_ns()?;
        let unix_epoch_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX));
        Ok(Self {
            epoch_ns,
            unix_epoch_us,
        })
    }
}

impl Clock for RealClock {
    fn now_ns(&self) -> u64 {
        // CLOCK_MONOTONIC cannot fail on Linux once it has been read in `new`.
        monotonic_ns().map_or(0, |t| t.saturating_sub(self.epoch_ns))
    }

    /// Interrupted sleeps (EINTR: a signal handler ran) are retried without a cap:
    /// every retry sleeps to the same absolute deadline, so a retry never extends the
    /// wait past it, and once the deadline has passed `clock_nanosleep` returns at
    /// once — time itself ends the retries. A cap (there was one, 64) could only
    /// return before the deadline, which the loop would take as its tick's time.
    fn sleep_until(&mut self, deadline_ns: u64) -> u64 {
        let target = ns_timespec(self.epoch_ns.saturating_add(deadline_ns));
        loop {
            match clock_nanosleep(
                ClockId::CLOCK_MONOTONIC,
                ClockNanosleepFlags::TIMER_ABSTIME,
                &target,
            ) {
                Ok(_) => break,
                Err(nix::Error::EINTR) => {}
                Err(_) => {
                    // Not expected on Linux (EINVAL, ENOTSUP); a relative sleep of what
                    // is left, which std retries after EINTR and never ends early.
                    let now = self.now_ns();
                    std::thread::sleep(Duration::from_nanos(deadline_ns.saturating_sub(now)));
                    break;
                }
            }
        }
        self.now_ns()
    }

    fn participant(&self) -> Self {
        *self
    }

    fn is_simulated(&self) -> bool {
        false
    }

    fn unix_epoch_us(&self) -> u64 {
        self.unix_epoch_us
    }
}

/// One participant's place in the clock: its deadline while it sleeps and the
/// condition variable it sleeps on. Each participant has its own, so that advancing
/// time wakes only those whose deadline it reached (one `notify_all` on a shared
/// condition woke every sleeper at every advance, and most went back to sleep: with
/// the loop, the PLC and the supervisor, two futex wake-ups in three were wasted).
///
/// An inline participant's slot holds its task instead (taken out while it runs); it has
/// no thread, so it is never counted among the participants that must be asleep.
struct Slot {
    deadline_ns: Option<u64>,
    wake: Arc<Condvar>,
    task: Option<Box<dyn Periodic>>,
}

impl fmt::Debug for Slot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Slot")
            .field("deadline_ns", &self.deadline_ns)
            .field("inline", &self.task.is_some())
            .finish()
    }
}

#[derive(Debug)]
struct SimState {
    now_ns: u64,
    participants: usize,
    asleep: usize,
    /// By participant slot (slots of participants that left stay, with no deadline).
    slots: Vec<Slot>,
}

impl SimState {
    fn new_slot(&mut self) -> (usize, Arc<Condvar>) {
        let wake = Arc::new(Condvar::new());
        self.slots.push(Slot {
            deadline_ns: None,
            wake: Arc::clone(&wake),
            task: None,
        });
        (self.slots.len() - 1, wake)
    }

    /// An inline participant due now (its deadline reached), by slot.
    fn due_task(&self) -> Option<usize> {
        self.slots
            .iter()
            .enumerate()
            .filter(|(_, s)| s.task.is_some() && s.deadline_ns.is_some_and(|d| d <= self.now_ns))
            .min_by_key(|(_, s)| s.deadline_ns)
            .map(|(i, _)| i)
    }

    /// Every inline participant's task, taken out of the clock (it ends).
    fn take_tasks(&mut self) -> Vec<Box<dyn Periodic>> {
        self.slots
            .iter_mut()
            .filter_map(|s| {
                s.deadline_ns = None;
                s.task.take()
            })
            .collect()
    }

    /// The earliest deadline of a sleeping participant, and its slot.
    fn earliest(&self) -> Option<(u64, usize)> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.deadline_ns.map(|d| (d, i)))
            .min()
    }
}

#[derive(Debug)]
struct SimShared {
    state: Mutex<SimState>,
    /// Simulated seconds per real second; 0: as fast as possible.
    speed: f64,
    real_start: Instant,
}

impl SimShared {
    fn lock(&self) -> MutexGuard<'_, SimState> {
        // A participant that panicked holds no invariant the others depend on.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// Simulated time shared by participants (module doc). Each handle is one
/// participant; dropping it leaves the set.
pub struct SimClock {
    shared: Arc<SimShared>,
    slot: usize,
    wake: Arc<Condvar>,
}

impl fmt::Debug for SimClock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SimClock")
            .field("slot", &self.slot)
            .field("speed", &self.shared.speed)
            .field("now_ns", &self.now_ns())
            .finish()
    }
}

/// A speed factor that is not a finite number ≥ 0.
#[derive(Debug, Error, PartialEq)]
#[error("simulation speed factor must be a finite number >= 0 (0: as fast as possible), got {0}")]
pub struct BadSpeed(pub f64);

impl SimClock {
    /// A simulated clock at time 0 running `speed`× real time (0: as fast as
    /// possible), and its first participant.
    pub fn new(speed: f64) -> Result<Self, BadSpeed> {
        if !(speed.is_finite() && speed >= 0.0) {
            return Err(BadSpeed(speed));
        }
        let mut state = SimState {
            now_ns: 0,
            participants: 1,
            asleep: 0,
            slots: Vec::with_capacity(4),
        };
        let (slot, wake) = state.new_slot();
        let shared = Arc::new(SimShared {
            state: Mutex::new(state),
            speed,
            real_start: Instant::now(),
        });
        Ok(Self { shared, slot, wake })
    }

    /// The speed factor (0: as fast as possible).
    pub fn speed(&self) -> f64 {
        self.shared.speed
    }

    fn paced_until(&self, sim_ns: u64) -> Option<Instant> {
        let speed = self.shared.speed;
        if speed > 0.0 {
            let real_s = sim_ns as f64 / NS_PER_S as f64 / speed;
            Some(self.shared.real_start + Duration::from_secs_f64(real_s.min(1e9)))
        } else {
            None
        }
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> u64 {
        self.shared.lock().now_ns
    }

    /// The last participant to fall asleep advances time to the earliest deadline and
    /// wakes exactly the participants due then; the others sleep on. One that finds
    /// someone due but not yet running waits: that one advances time when it sleeps
    /// again. An inline participant due runs on the thread that finds everyone else
    /// asleep, with the lock released (it counts as that thread being awake).
    fn sleep_until(&mut self, deadline_ns: u64) -> u64 {
        let shared = Arc::clone(&self.shared);
        let wake = Arc::clone(&self.wake);
        let mut st = shared.lock();
        if deadline_ns <= st.now_ns {
            return st.now_ns;
        }
        st.slots[self.slot].deadline_ns = Some(deadline_ns);
        st.asleep += 1;
        while st.now_ns < deadline_ns {
            if st.asleep >= st.participants
                && let Some(due) = st.due_task()
            {
                st = run_inline(&shared, st, due);
                continue;
            }
            let next = match st.earliest() {
                Some((next, _)) if st.asleep >= st.participants && next > st.now_ns => next,
                // Someone is awake, or due and not yet running.
                _ => {
                    st = wake.wait(st).unwrap_or_else(PoisonError::into_inner);
                    continue;
                }
            };
            if let Some(at) = self.paced_until(next) {
                let real_now = Instant::now();
                if real_now < at {
                    st = wake
                        .wait_timeout(st, at - real_now)
                        .unwrap_or_else(PoisonError::into_inner)
                        .0;
                    continue;
                }
            }
            st.now_ns = next;
            for (i, slot) in st.slots.iter().enumerate() {
                if i != self.slot
                    && slot.task.is_none()
                    && slot.deadline_ns.is_some_and(|d| d <= next)
                {
                    slot.wake.notify_one();
                }
            }
        }
        st.slots[self.slot].deadline_ns = None;
        st.asleep -= 1;
        st.now_ns
    }

    fn participant(&self) -> Self {
        let mut st = self.shared.lock();
        st.participants += 1;
        let (slot, wake) = st.new_slot();
        drop(st);
        Self {
            shared: Arc::clone(&self.shared),
            slot,
            wake,
        }
    }

    fn is_simulated(&self) -> bool {
        true
    }

    fn unix_epoch_us(&self) -> u64 {
        0
    }

    /// The task's first deadline is its own; the clock's time does not move for it.
    fn attach(&self, task: Box<dyn Periodic>) -> Result<(), Box<dyn Periodic>> {
        let mut st = self.shared.lock();
        let (slot, _) = st.new_slot();
        st.slots[slot].deadline_ns = Some(task.next_deadline_ns());
        st.slots[slot].task = Some(task);
        Ok(())
    }
}

/// Runs the inline participant in slot `due` (due now) with the lock released, then puts
/// it back with its next deadline, or ends it.
fn run_inline<'a>(
    shared: &'a SimShared,
    mut st: MutexGuard<'a, SimState>,
    due: usize,
) -> MutexGuard<'a, SimState> {
    let Some(mut task) = st.slots[due].task.take() else {
        return st;
    };
    st.slots[due].deadline_ns = None;
    let now_ns = st.now_ns;
    // This thread is awake while the task runs: nobody else advances time meanwhile.
    st.asleep -= 1;
    drop(st);
    let more = task.wake(now_ns);
    let next_ns = task.next_deadline_ns();
    let mut st = shared.lock();
    st.asleep += 1;
    if more {
        st.slots[due].deadline_ns = Some(next_ns);
        st.slots[due].task = Some(task);
        st
    } else {
        drop(st);
        task.finish(RtStatus::default());
        shared.lock()
    }
}

impl Drop for SimClock {
    fn drop(&mut self) {
        let mut st = self.shared.lock();
        st.participants = st.participants.saturating_sub(1);
        st.slots[self.slot].deadline_ns = None;
        if st.participants == 0 {
            // No thread is left to run the inline participants: they end here.
            let tasks = st.take_tasks();
            drop(st);
            for task in tasks {
                task.finish(RtStatus::default());
            }
            return;
        }
        // The others may all be asleep now: one of them advances time (an inline
        // participant has no thread to wake; the earliest sleeping thread runs it).
        if st.asleep >= st.participants
            && let Some(first) = st
                .slots
                .iter()
                .enumerate()
                .filter(|(_, s)| s.task.is_none() && s.deadline_ns.is_some())
                .min_by_key(|(_, s)| s.deadline_ns)
                .map(|(i, _)| i)
        {
            st.slots[first].wake.notify_one();
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    type Log = Arc<Mutex<Vec<(u64, &'static str)>>>;

    /// A thread that sleeps to `phase + 10k` for `ticks` k on `clock`, logging each wake-up.
    fn sleeper(
        mut clock: SimClock,
        phase: u64,
        ticks: u64,
        name: &'static str,
        log: &Log,
    ) -> std::thread::JoinHandle<()> {
        let log = Arc::clone(log);
        std::thread::spawn(move || {
            for k in 0..ticks {
                let t = clock.sleep_until(phase + 10 * k);
                log.lock().unwrap().push((t, name));
            }
        })
    }

    #[test]
    fn deadlines_are_aligned_to_the_phase() {
        assert_eq!(next_deadline_after(0, 10, 3), 3);
        assert_eq!(next_deadline_after(3, 10, 3), 13);
        assert_eq!(next_deadline_after(12, 10, 3), 13);
        assert_eq!(next_deadline_after(13, 10, 3), 23);
        // On time, and 2.2 periods late: the next deadline not yet passed.
        assert_eq!(deadline_after_wake(100, 100, 10), 110);
        assert_eq!(deadline_after_wake(0, 22, 10), 30);
    }

    #[test]
    fn a_lone_participant_jumps_to_its_deadline() {
        let mut c = SimClock::new(0.0).unwrap();
        assert_eq!(c.sleep_until(5_000), 5_000);
        assert_eq!(c.now_ns(), 5_000);
        // A passed deadline returns at once.
        assert_eq!(c.sleep_until(10), 5_000);
    }

    #[test]
    fn participants_interleave_by_deadline() {
        let a = SimClock::new(0.0).unwrap();
        let b = a.participant();
        let log = Arc::new(Mutex::new(Vec::new()));
        let ta = sleeper(a, 2, 50, "a", &log);
        let tb = sleeper(b, 7, 50, "b", &log);
        ta.join().unwrap();
        tb.join().unwrap();
        let log = log.lock().unwrap();
        assert_eq!(log.len(), 100);
        for (i, (t, name)) in log.iter().enumerate() {
            let k = (i / 2) as u64;
            let expected = if i % 2 == 0 {
                (2 + 10 * k, "a")
            } else {
                (7 + 10 * k, "b")
            };
            assert_eq!((*t, *name), expected);
        }
    }

    /// The loop, the PLC and the supervisor, at their phases; the supervisor leaves
    /// half-way (a runner dropped) while the others sleep, and time goes on for them.
    #[test]
    fn three_participants_interleave_and_one_can_leave() {
        let a = SimClock::new(0.0).unwrap();
        let b = a.participant();
        let c = a.participant();
        let log = Arc::new(Mutex::new(Vec::new()));
        let run = |clock, phase, ticks, name| sleeper(clock, phase, ticks, name, &log);
        let ta = run(a, 2, 1000, "loop");
        let tb = run(b, 5, 1000, "plc");
        let tc = run(c, 8, 500, "supervisor");
        for t in [ta, tb, tc] {
            t.join().unwrap();
        }
        let log = log.lock().unwrap();
        assert_eq!(log.len(), 2500);
        let mut expected: Vec<(u64, &str)> = (0..1000)
            .flat_map(|k| [(2 + 10 * k, "loop"), (5 + 10 * k, "plc")])
            .chain((0..500).map(|k| (8 + 10 * k, "supervisor")))
            .collect();
        expected.sort_unstable();
        assert_eq!(*log, expected);
    }

    /// A task that logs its wake-ups at `phase + 10k` and stops after `ticks`.
    struct Logger {
        name: &'static str,
        phase: u64,
        k: u64,
        ticks: u64,
        log: Log,
        finished: Arc<Mutex<Option<u64>>>,
    }

    impl Periodic for Logger {
        fn next_deadline_ns(&self) -> u64 {
            self.phase + 10 * self.k
        }
        fn wake(&mut self, woke_ns: u64) -> bool {
            if self.k >= self.ticks {
                return false;
            }
            self.log.lock().unwrap().push((woke_ns, self.name));
            self.k += 1;
            true
        }
        fn finish(self: Box<Self>, _rt: RtStatus) {
            *self.finished.lock().unwrap() = Some(self.k);
        }
    }

    /// An inline participant runs exactly where a thread of its own would: interleaved
    /// by deadline with the threads', at its own simulated times, and it ends (with its
    /// report) when the clock's last participant leaves.
    #[test]
    fn an_inline_participant_interleaves_like_a_thread() {
        let main = SimClock::new(0.0).unwrap();
        let other = main.participant();
        let log = Arc::new(Mutex::new(Vec::new()));
        let finished = Arc::new(Mutex::new(None));
        let plc = Logger {
            name: "plc",
            phase: 5,
            k: 0,
            ticks: u64::MAX,
            log: Arc::clone(&log),
            finished: Arc::clone(&finished),
        };
        assert!(main.attach(Box::new(plc)).is_ok());
        let run = |clock, phase, ticks, name| sleeper(clock, phase, ticks, name, &log);
        let loop_thread = run(other, 2, 300, "loop");
        let supervisor = run(main, 8, 200, "supervisor");
        supervisor.join().unwrap();
        loop_thread.join().unwrap();
        let log = log.lock().unwrap();
        // The task ran while either thread was still there, and ended with the last.
        let plc_ticks = log.iter().filter(|(_, n)| *n == "plc").count() as u64;
        assert_eq!(*finished.lock().unwrap(), Some(plc_ticks));
        assert!(plc_ticks >= 200, "the PLC ran {plc_ticks} times");
        let mut expected: Vec<(u64, &str)> = (0..300)
            .map(|k| (2 + 10 * k, "loop"))
            .chain((0..200).map(|k| (8 + 10 * k, "supervisor")))
            .chain((0..plc_ticks).map(|k| (5 + 10 * k, "plc")))
            .collect();
        expected.sort_unstable();
        assert_eq!(*log, expected);
    }

    /// A lone participant with two inline tasks runs them in deadline order while it
    /// sleeps; a task that says it is done is reported at once and never woken again.
    #[test]
    fn inline_tasks_run_in_the_sleeping_thread_and_end_when_done() {
        let mut c = SimClock::new(0.0).unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let (a_done, b_done) = (Arc::new(Mutex::new(None)), Arc::new(Mutex::new(None)));
        for (name, phase, ticks, done) in [("a", 3, 2, &a_done), ("b", 6, 100, &b_done)] {
            let task = Logger {
                name,
                phase,
                k: 0,
                ticks,
                log: Arc::clone(&log),
                finished: Arc::clone(done),
            };
            assert!(c.attach(Box::new(task)).is_ok());
        }
        assert_eq!(c.sleep_until(40), 40);
        assert_eq!(
            *log.lock().unwrap(),
            [
                (3, "a"),
                (6, "b"),
                (13, "a"),
                (16, "b"),
                (26, "b"),
                (36, "b")
            ]
        );
        assert_eq!(
            *a_done.lock().unwrap(),
            Some(2),
            "a ended at its third wake-up"
        );
        assert_eq!(*b_done.lock().unwrap(), None);
        drop(c);
        assert_eq!(*b_done.lock().unwrap(), Some(4), "b ended with the clock");
    }

    #[test]
    fn a_real_clock_gives_tasks_back() {
        let c = RealClock::new().unwrap();
        let task = Logger {
            name: "x",
            phase: 0,
            k: 0,
            ticks: 1,
            log: Arc::new(Mutex::new(Vec::new())),
            finished: Arc::new(Mutex::new(None)),
        };
        assert!(c.attach(Box::new(task)).is_err());
    }

    #[test]
    fn paced_time_follows_real_time() {
        let mut c = SimClock::new(10.0).unwrap();
        let started = Instant::now();
        c.sleep_until(200_000_000); // 0.2 s simulated = 20 ms real
        let real = started.elapsed();
        assert!(real >= Duration::from_millis(19), "{real:?}");
    }

    #[test]
    fn real_clock_sleeps_to_absolute_deadlines() {
        let mut c = RealClock::new().unwrap();
        let deadline = c.now_ns() + 2_000_000;
        let woke = c.sleep_until(deadline);
        assert!(woke >= deadline);
        assert!(c.unix_epoch_us() > 1_600_000_000_000_000);
    }

    /// A sleeping thread hit by more signals than the old retry cap (64) still wakes
    /// no earlier than its deadline.
    #[test]
    fn real_clock_sleeps_through_signals_to_its_deadline() {
        use std::sync::atomic::{AtomicBool, Ordering};

        use nix::sys::pthread::{pthread_kill, pthread_self};
        use nix::sys::signal::Signal;

        // A handler, so that a signal interrupts the sleep instead of ending the
        // process or being ignored.
        let seen = Arc::new(AtomicBool::new(false));
        let id = signal_hook::flag::register(Signal::SIGUSR1 as i32, Arc::clone(&seen)).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let sleeper = std::thread::spawn(move || {
            let mut c = RealClock::new().unwrap();
            let deadline = c.now_ns() + 300_000_000;
            tx.send(pthread_self()).unwrap();
            (deadline, c.sleep_until(deadline))
        });
        let thread = rx.recv().unwrap();
        let mut sent = 0;
        // The thread is not joined yet, so its id stays valid even once it returns.
        while !sleeper.is_finished() && sent < 5_000 {
            pthread_kill(thread, Signal::SIGUSR1).unwrap();
            sent += 1;
            std::thread::sleep(Duration::from_micros(200));
        }
        let (deadline, woke) = sleeper.join().unwrap();
        signal_hook::low_level::unregister(id);
        assert!(seen.load(Ordering::SeqCst));
        assert!(sent > 64, "only {sent} signals reached the sleeper");
        assert!(woke >= deadline, "woke {} ns early", deadline - woke);
    }

    #[test]
    fn bad_speed_is_refused() {
        assert!(SimClock::new(-1.0).is_err());
        assert!(SimClock::new(f64::NAN).is_err());
    }
}
