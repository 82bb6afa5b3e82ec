//! How the servo thread and the threads beside it are scheduled.
//!
//! A servo tick sleeps until it is due, then must get a core at once. On a
//! controller with few cores, the episode recorder (camera capture, JPEG,
//! zstd) and the network thread are often running when a tick wakes; with
//! Linux's default EEVDF scheduler a waking thread of normal priority may wait
//! for the running one's slice to end (about 3 ms on two cores), and the tick
//! is late by that much. Measured on this project's 2-core box, interleaved
//! (`cargo bench -p tacsushi-executor --bench servo`): p99 lateness with
//! recording was 2.7x the p99 without until the servo thread asked for a short
//! slice.
//!
//! [`ServoSched`] says what the servo thread asks for:
//! - `slice` (the default): a 100 us scheduler slice for the servo thread, Linux
//!   6.12's latency hint for normal-priority threads (`sched_setattr` with a
//!   `sched_runtime`). A thread with a shorter slice than the running one
//!   preempts it on wake-up. Needs no privilege; an older kernel ignores it and
//!   the summary says so.
//! - `fifo[:PRIO]`: the real-time `SCHED_FIFO` class, as `ros_control` loops
//!   run. Needs `CAP_SYS_NICE` or an `RLIMIT_RTPRIO` at least PRIO; refused
//!   otherwise, with the fix. The kernel's real-time throttling (95 % of each
//!   second by default) keeps a runaway loop from taking the core entirely.
//! - `inherit`: leave the thread as the process was started (`chrt`, systemd).
//!
//! Either request sets `reset-on-fork`, so threads the servo thread spawns do
//! not inherit it, and its timer slack is set to 1 ns, so its sleeps end when
//! due instead of up to 50 us later. [`Background`] is for the recorder's
//! threads: normal policy, default slice, a nice value, and off the servo
//! CPU.
//!
//! Two more opt-in settings make the servo thread real-time the way
//! controllers run theirs (ros2_control, dora's real-time guide), each
//! refused at start-up with the fix when the process may not have it:
//! - `--lock-memory` ([`memory`]): `mlockall`, no page faults mid-run; needs
//!   `CAP_IPC_LOCK` or `ulimit -l unlimited` (`LimitMEMLOCK=infinity`).
//! - `--servo-cpu K` ([`affinity`]): the servo thread alone on CPU K, the
//!   recorder's threads (camera render, JPEG, zstd) and the network on the
//!   other allowed CPUs; needs K in the allowed set and one CPU more.
//!
//! With `--servo-sched fifo:PRIO` (the real-time priority other tools call
//! `--rt-priority`), these are what the shipped systemd unit runs with.

pub mod affinity;
pub mod memory;

pub use affinity::{AffinityError, CpuSet, Pinned, PinnedServo, ServoCpu};
pub use memory::{LockError, MemoryLock, check_lock_memory, lock_memory, memory_lock_state, unlock_memory};

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// The servo thread's slice by default.
pub const DEFAULT_SLICE: Duration = Duration::from_micros(100);
/// `SCHED_FIFO` priority when `fifo` names none (mid-range: above ordinary
/// real-time helpers, below the kernel's own threaded interrupts at 50+).
pub const DEFAULT_FIFO_PRIORITY: u8 = 40;

/// What the servo thread asks the scheduler for (`--servo-sched`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoSched {
    /// A short EEVDF slice: preempts normal-priority threads on wake-up.
    Slice(Duration),
    /// `SCHED_FIFO` at this priority (1-99).
    Fifo(u8),
    /// Leave the thread's scheduling as it is.
    Inherit,
}

impl Default for ServoSched {
    fn default() -> Self {
        Self::Slice(DEFAULT_SLICE)
    }
}

impl fmt::Display for ServoSched {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Slice(d) => write!(f, "slice:{}us", d.as_micros()),
            Self::Fifo(p) => write!(f, "fifo:{p}"),
            Self::Inherit => f.write_str("inherit"),
        }
    }
}

/// A `--servo-sched` value that does not parse.
#[derive(Debug, thiserror::Error)]
#[error("{value:?}: {why} (use slice, slice:200us, fifo, fifo:40 or inherit)")]
pub struct ParseServoSchedError {
    value: String,
    why: String,
}

impl FromStr for ServoSched {
    type Err = ParseServoSchedError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |why: &str| ParseServoSchedError { value: s.to_owned(), why: why.to_owned() };
        let (kind, arg) = match s.split_once(':') {
            Some((k, a)) => (k, Some(a)),
            None => (s, None),
        };
        match (kind, arg) {
            ("inherit", None) => Ok(Self::Inherit),
            ("slice", None) => Ok(Self::Slice(DEFAULT_SLICE)),
            ("slice", Some(a)) => {
                let d = humantime::parse_duration(a).map_err(|e| err(&format!("slice length: {e}")))?;
                // The kernel clamps custom slices to 0.1-100 ms.
                if d < Duration::from_micros(100) || d > Duration::from_millis(100) {
                    return Err(err("the slice must be between 100us and 100ms"));
                }
                Ok(Self::Slice(d))
            }
            ("fifo", None) => Ok(Self::Fifo(DEFAULT_FIFO_PRIORITY)),
            ("fifo", Some(a)) => match a.parse::<u8>() {
                Ok(p @ 1..=99) => Ok(Self::Fifo(p)),
                _ => Err(err("the SCHED_FIFO priority must be 1-99")),
            },
            _ => Err(err("unknown scheduling")),
        }
    }
}

/// What the servo thread got, for the run summary.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Applied {
    /// The kernel took the slice (read back).
    Slice {
        /// The slice, us.
        us: u64,
    },
    /// The kernel has no custom slices (before Linux 6.12, or not Linux): the
    /// thread runs with the default slice.
    SliceUnsupported,
    /// `SCHED_FIFO` at this priority.
    Fifo {
        /// The priority.
        priority: u8,
    },
    /// Left as started.
    Inherited,
    /// A `slice` request found the thread already real-time (started under
    /// `chrt`, say) and left it so.
    AlreadyRealtime,
}

impl fmt::Display for Applied {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Slice { us } => write!(f, "slice {us} us"),
            Self::SliceUnsupported => f.write_str("default slice (this kernel has no custom slices; Linux 6.12+ has)"),
            Self::Fifo { priority } => write!(f, "SCHED_FIFO {priority}"),
            Self::Inherited => f.write_str("inherited"),
            Self::AlreadyRealtime => f.write_str("already real-time, left as started"),
        }
    }
}

/// The servo thread's scheduling could not be set.
#[derive(Debug, thiserror::Error)]
pub enum SchedError {
    /// `SCHED_FIFO` refused for lack of privilege.
    #[error(
        "--servo-sched fifo:{priority}: not permitted ({cause}); give the executor CAP_SYS_NICE \
         (setcap cap_sys_nice+ep), raise its real-time limit (ulimit -r {priority}, or LimitRTPRIO={priority} \
         in its systemd unit), or use --servo-sched slice"
    )]
    FifoNotPermitted {
        /// The priority asked for.
        priority: u8,
        /// The kernel's answer (in the message, not a chained source: said once).
        cause: std::io::Error,
    },
    /// Another failure of the system call.
    #[error("--servo-sched {sched}: {cause}")]
    Os {
        /// What was asked.
        sched: ServoSched,
        /// The kernel's answer (in the message).
        cause: std::io::Error,
    },
}

/// Applies `sched` to the calling thread (the servo thread). A slice the
/// kernel does not know is not an error (see [`Applied::SliceUnsupported`]);
/// a refused `fifo` is.
pub fn apply_to_current_thread(sched: ServoSched) -> Result<Applied, SchedError> {
    imp::apply(sched)
}

/// What [`apply_to_current_thread`] would answer for `sched`, asked of a
/// short-lived thread (so the caller keeps its own scheduling): `fifo` is
/// tried for real, so every refusal the kernel has (no `CAP_SYS_NICE`, an
/// `RLIMIT_RTPRIO` too low, a cgroup without real-time runtime) shows here
/// as it would at start-up. For `config-check`.
pub fn check_servo_sched(sched: ServoSched) -> Result<(), SchedError> {
    if !matches!(sched, ServoSched::Fifo(_)) {
        return Ok(());
    }
    match std::thread::Builder::new().name("sched-check".into()).spawn(move || imp::apply(sched).map(|_| ())) {
        Ok(handle) => handle.join().unwrap_or(Ok(())),
        // No thread to try on: start-up will say what it finds.
        Err(_) => Ok(()),
    }
}

/// How a thread beside the servo loop runs (the recorder's sampler and
/// writer, the network): normal policy, the default slice, `nice` (0 to 19),
/// and, when the servo thread is pinned (`--servo-cpu`), the other CPUs. So
/// these threads never take over a request the servo thread made, even when
/// the whole process was started real-time.
///
/// Made on the spawning thread ([`Background::new`], which notes where the
/// pinned servo thread wants its helpers), entered on the new thread
/// ([`Background::enter`]). Best effort: a refusal leaves the thread as it was.
#[derive(Debug, Clone)]
pub struct Background {
    nice: i32,
    cpus: Option<CpuSet>,
}

impl Background {
    /// For a thread the calling thread is about to spawn.
    pub fn new(nice: i32) -> Self {
        Self { nice, cpus: affinity::beside_current_thread() }
    }

    /// Applies it to the calling thread (the new one).
    pub fn enter(&self) {
        imp::background(self.nice);
        if let Some(cpus) = &self.cpus {
            affinity::move_current_thread(cpus);
        }
    }
}

/// The calling thread's scheduler slice as the kernel reports it (`None`
/// where the kernel reports none, before Linux 6.12 or off Linux). For the
/// tests: the summary reports what [`apply_to_current_thread`] read back.
#[cfg(test)]
fn current_slice() -> Option<Duration> {
    imp::current_slice()
}

#[cfg(target_os = "linux")]
mod imp {
    use super::{Applied, SchedError, ServoSched};

    /// `struct sched_attr`, first version (48 bytes), from `linux/sched/types.h`.
    #[repr(C)]
    #[derive(Default)]
    struct SchedAttr {
        size: u32,
        policy: u32,
        flags: u64,
        nice: i32,
        priority: u32,
        runtime: u64,
        deadline: u64,
        period: u64,
    }

    const SCHED_FLAG_RESET_ON_FORK: u64 = 0x01;

    fn get() -> std::io::Result<SchedAttr> {
        let mut attr = SchedAttr::default();
        // SAFETY: the kernel writes at most `size` (48) bytes into `attr`, a
        // live, correctly laid-out struct; pid 0 is the calling thread.
        let r =
            unsafe { libc::syscall(libc::SYS_sched_getattr, 0, &mut attr as *mut SchedAttr, std::mem::size_of::<SchedAttr>() as u32, 0) };
        if r == 0 { Ok(attr) } else { Err(std::io::Error::last_os_error()) }
    }

    fn set(attr: &mut SchedAttr) -> std::io::Result<()> {
        attr.size = std::mem::size_of::<SchedAttr>() as u32;
        // SAFETY: the kernel reads `size` bytes of `attr`; pid 0 is the calling thread.
        let r = unsafe { libc::syscall(libc::SYS_sched_setattr, 0, attr as *const SchedAttr, 0) };
        if r == 0 { Ok(()) } else { Err(std::io::Error::last_os_error()) }
    }

    fn precise_timers() {
        // SAFETY: PR_SET_TIMERSLACK takes a value, no pointer; it affects only this thread.
        unsafe {
            libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
        }
    }

    fn is_realtime(policy: u32) -> bool {
        policy == libc::SCHED_FIFO as u32 || policy == libc::SCHED_RR as u32
    }

    pub(super) fn apply(sched: ServoSched) -> Result<Applied, SchedError> {
        let os = |cause| SchedError::Os { sched, cause };
        match sched {
            ServoSched::Inherit => Ok(Applied::Inherited),
            ServoSched::Slice(slice) => {
                let mut attr = get().map_err(os)?;
                if is_realtime(attr.policy) {
                    return Ok(Applied::AlreadyRealtime);
                }
                // Keeps the policy and nice value, changes only the slice.
                attr.runtime = slice.as_nanos() as u64;
                attr.flags = SCHED_FLAG_RESET_ON_FORK;
                attr.priority = 0;
                match set(&mut attr) {
                    Ok(()) => {}
                    // Kernels before custom slices may refuse a runtime
                    // outside SCHED_DEADLINE rather than ignore it.
                    Err(e) if e.raw_os_error() == Some(libc::EINVAL) => return Ok(Applied::SliceUnsupported),
                    Err(e) => return Err(os(e)),
                }
                precise_timers();
                let got = get().map_err(os)?;
                Ok(if got.runtime == slice.as_nanos() as u64 {
                    Applied::Slice { us: got.runtime / 1000 }
                } else {
                    Applied::SliceUnsupported
                })
            }
            ServoSched::Fifo(priority) => {
                let mut attr = SchedAttr {
                    policy: libc::SCHED_FIFO as u32,
                    flags: SCHED_FLAG_RESET_ON_FORK,
                    priority: u32::from(priority),
                    ..SchedAttr::default()
                };
                set(&mut attr).map_err(|source| {
                    if source.raw_os_error() == Some(libc::EPERM) { SchedError::FifoNotPermitted { priority, cause: source } } else { os(source) }
                })?;
                precise_timers();
                Ok(Applied::Fifo { priority })
            }
        }
    }

    pub(super) fn background(nice: i32) {
        // Normal policy, runtime 0 (the default slice), the nice value; also
        // leaves a real-time class the thread inherited. A reset-on-fork flag
        // the thread has is kept: only a privileged thread may clear it.
        let flags = get().map_or(0, |a| a.flags & SCHED_FLAG_RESET_ON_FORK);
        let mut attr = SchedAttr { policy: libc::SCHED_OTHER as u32, flags, nice: nice.clamp(0, 19), ..SchedAttr::default() };
        if set(&mut attr).is_err() {
            // Old kernels without sched_setattr: at least the nice value.
            // SAFETY: gettid and setpriority take no pointers; they affect only this thread.
            unsafe {
                let tid = libc::gettid();
                let _ = libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice.clamp(0, 19));
            }
        }
    }

    #[cfg(test)]
    pub(super) fn current_slice() -> Option<std::time::Duration> {
        get().ok().filter(|a| !is_realtime(a.policy) && a.runtime > 0).map(|a| std::time::Duration::from_nanos(a.runtime))
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use super::{Applied, SchedError, ServoSched};

    pub(super) fn apply(sched: ServoSched) -> Result<Applied, SchedError> {
        match sched {
            ServoSched::Inherit => Ok(Applied::Inherited),
            ServoSched::Slice(_) => Ok(Applied::SliceUnsupported),
            ServoSched::Fifo(_) => Err(SchedError::Os { sched, cause: std::io::Error::from(std::io::ErrorKind::Unsupported) }),
        }
    }

    pub(super) fn background(_nice: i32) {}

    #[cfg(test)]
    pub(super) fn current_slice() -> Option<std::time::Duration> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `f` on a fresh thread, so a test's scheduling does not leak into
    /// the test harness's threads.
    fn on_thread<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        std::thread::spawn(f).join().expect("test thread")
    }

    #[test]
    fn servo_sched_values_parse_and_print_back() {
        let cases = [
            ("slice", ServoSched::Slice(Duration::from_micros(100)), "slice:100us"),
            ("slice:250us", ServoSched::Slice(Duration::from_micros(250)), "slice:250us"),
            ("slice:1ms", ServoSched::Slice(Duration::from_millis(1)), "slice:1000us"),
            ("fifo", ServoSched::Fifo(40), "fifo:40"),
            ("fifo:80", ServoSched::Fifo(80), "fifo:80"),
            ("inherit", ServoSched::Inherit, "inherit"),
        ];
        for (text, want, shown) in cases {
            let got: ServoSched = text.parse().unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(got, want, "{text}");
            assert_eq!(got.to_string(), shown);
            assert_eq!(shown.parse::<ServoSched>().ok(), Some(want), "{shown} round-trips");
        }
        assert_eq!(ServoSched::default(), ServoSched::Slice(DEFAULT_SLICE));
    }

    #[test]
    fn bad_servo_sched_values_name_the_flag_and_the_choices() {
        for (text, why) in [
            ("fast", "unknown scheduling"),
            ("fifo:0", "1-99"),
            ("fifo:100", "1-99"),
            ("slice:50us", "between 100us and 100ms"),
            ("slice:1s", "between 100us and 100ms"),
            ("slice:soon", "slice length"),
            ("inherit:1", "unknown scheduling"),
        ] {
            let e = text.parse::<ServoSched>().expect_err(text).to_string();
            assert!(e.contains(text) && e.contains(why) && e.contains("fifo:40"), "{text}: {e}");
        }
    }

    #[test]
    fn a_slice_is_read_back_and_not_inherited_by_threads_spawned_after() {
        let (applied, own, child) = on_thread(|| {
            let applied = apply_to_current_thread(ServoSched::Slice(Duration::from_micros(300))).expect("slice");
            let own = current_slice();
            let child = std::thread::spawn(current_slice).join().expect("child");
            (applied, own, child)
        });
        match applied {
            Applied::Slice { us } => {
                assert_eq!(us, 300);
                assert_eq!(own, Some(Duration::from_micros(300)));
                // Reset on fork: the child has the kernel's default slice.
                assert_ne!(child, Some(Duration::from_micros(300)), "a spawned thread inherited the servo slice");
            }
            // A kernel without custom slices: nothing to read back.
            Applied::SliceUnsupported => assert_eq!(own, None),
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn background_gives_a_servo_thread_back_the_default_slice() {
        let (before, after) = on_thread(|| {
            let _ = apply_to_current_thread(ServoSched::Slice(Duration::from_micros(200)));
            let before = current_slice();
            Background::new(10).enter();
            (before, current_slice())
        });
        if before == Some(Duration::from_micros(200)) {
            assert_ne!(after, before);
        }
    }

    #[test]
    fn fifo_is_applied_and_reset_on_fork_or_refused_naming_the_fix() {
        let result = on_thread(|| {
            apply_to_current_thread(ServoSched::Fifo(10)).map(|applied| {
                // SAFETY: sched_getscheduler takes no pointer; pid 0 is the calling thread.
                let own = unsafe { libc::sched_getscheduler(0) };
                let child = std::thread::spawn(|| unsafe { libc::sched_getscheduler(0) }).join().expect("child");
                (applied, own, child)
            })
        });
        match result {
            Ok((applied, own, child)) => {
                assert_eq!(applied, Applied::Fifo { priority: 10 });
                assert_eq!(own & !libc::SCHED_RESET_ON_FORK, libc::SCHED_FIFO);
                assert_eq!(child, libc::SCHED_OTHER, "a spawned thread inherited SCHED_FIFO");
            }
            Err(e @ SchedError::FifoNotPermitted { .. }) => {
                let m = e.to_string();
                assert!(m.contains("CAP_SYS_NICE") && m.contains("ulimit -r 10") && m.contains("--servo-sched slice"), "{m}");
            }
            Err(e) => panic!("{e}"),
        }
    }

    #[test]
    fn inherit_changes_nothing() {
        let (before, applied, after) = on_thread(|| {
            let before = current_slice();
            (before, apply_to_current_thread(ServoSched::Inherit).expect("inherit"), current_slice())
        });
        assert_eq!(applied, Applied::Inherited);
        assert_eq!(before, after);
    }
}
