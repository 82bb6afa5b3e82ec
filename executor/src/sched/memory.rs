//! `--lock-memory`: every page of the executor kept in RAM (`mlockall`
//! with `MCL_CURRENT | MCL_FUTURE`), so a servo tick never waits for a page
//! the kernel swapped out or has yet to fault in.
//!
//! Locking needs `CAP_IPC_LOCK` or a locked-memory limit (`RLIMIT_MEMLOCK`)
//! that covers the process. A finite limit that covers it now is refused
//! too: with `MCL_FUTURE`, an allocation that would exceed it fails, and a
//! failed allocation mid-run stops the executor. So the rule is: the
//! capability, or an unlimited limit; otherwise the run stops at start-up
//! naming the fix. Once locked, memory stays locked for the life of the
//! process (a controller's process is its run).

use std::fmt;

/// What the process may lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LockPrivilege {
    /// `RLIMIT_MEMLOCK` in bytes; `None` = unlimited.
    pub limit_bytes: Option<u64>,
    /// Whether `CAP_IPC_LOCK` is effective (no limit applies then).
    pub cap_ipc_lock: bool,
}

impl LockPrivilege {
    /// Whether every page the run will ever map can be locked.
    pub fn sufficient(&self) -> bool {
        self.cap_ipc_lock || self.limit_bytes.is_none()
    }

    /// The process's own.
    pub fn of_process() -> std::io::Result<Self> {
        imp::privilege()
    }
}

/// The fix, as every refusal names it.
const HOW: &str = "run the executor with `ulimit -l unlimited`, LimitMEMLOCK=infinity in its systemd unit, or \
                   CAP_IPC_LOCK (setcap cap_ipc_lock+ep, AmbientCapabilities=CAP_IPC_LOCK), or leave --lock-memory out";

/// `--lock-memory` refused.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// A finite limit and no capability.
    #[error(
        "--lock-memory: the executor may lock only {} (RLIMIT_MEMLOCK) and has no CAP_IPC_LOCK, so memory it allocates \
         during the run could not be locked; {HOW}",
        bytes(*limit_bytes)
    )]
    LimitTooLow {
        /// The limit, bytes.
        limit_bytes: u64,
    },
    /// `mlockall` failed anyway.
    #[error("--lock-memory: mlockall failed ({source}); {HOW}")]
    Refused {
        /// The kernel's answer.
        source: std::io::Error,
    },
    /// The privilege could not be read.
    #[error("--lock-memory: cannot read the locked-memory limit or capabilities: {source}")]
    Os {
        /// Why.
        source: std::io::Error,
    },
}

fn bytes(n: u64) -> String {
    match n {
        n if n >= 1 << 30 && n % (1 << 30) == 0 => format!("{} GiB", n >> 30),
        n if n >= 1 << 20 && n % (1 << 20) == 0 => format!("{} MiB", n >> 20),
        n if n >= 1 << 10 && n % (1 << 10) == 0 => format!("{} KiB", n >> 10),
        n => format!("{n} bytes"),
    }
}

/// The refusal `privilege` calls for, before any system call: `None` when
/// it may lock.
pub fn refusal(privilege: LockPrivilege) -> Option<LockError> {
    match privilege.limit_bytes {
        Some(limit_bytes) if !privilege.sufficient() => Some(LockError::LimitTooLow { limit_bytes }),
        _ => None,
    }
}

/// What [`lock_memory`] would refuse, without locking (for `config-check`).
pub fn check_lock_memory() -> Result<(), LockError> {
    let privilege = LockPrivilege::of_process().map_err(|source| LockError::Os { source })?;
    refusal(privilege).map_or(Ok(()), Err)
}

/// Locks all of the process's memory, now and from now on; refused (with
/// the fix) when it cannot hold for the whole run. Returns the state read back.
pub fn lock_memory() -> Result<MemoryLock, LockError> {
    check_lock_memory()?;
    imp::lock_all().map_err(|source| LockError::Refused { source })?;
    memory_lock_state().map_err(|source| LockError::Os { source })
}

/// Undoes [`lock_memory`] for the whole process (`munlockall`): for a
/// benchmark that compares runs with and without it in one process.
pub fn unlock_memory() {
    imp::unlock_all();
}

/// The process's locked and resident memory (`VmLck`, `VmRSS` of
/// `/proc/self/status`). Locked counts the mappings locked, reserved
/// address space included, so it may exceed resident.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MemoryLock {
    /// Mappings locked, KiB.
    pub locked_kib: u64,
    /// Resident, KiB.
    pub resident_kib: u64,
}

impl fmt::Display for MemoryLock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "memory locked (mlockall): {:.1} MiB of mappings locked, {:.1} MiB resident",
            self.locked_kib as f64 / 1024.0,
            self.resident_kib as f64 / 1024.0
        )
    }
}

/// Reads [`MemoryLock`] from `/proc/self/status`.
pub fn memory_lock_state() -> std::io::Result<MemoryLock> {
    let text = std::fs::read_to_string("/proc/self/status")?;
    parse_status(&text).ok_or_else(|| std::io::Error::other("/proc/self/status has no VmLck or VmRSS"))
}

fn status_field<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    text.lines().find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(':'))).map(str::trim)
}

fn kib(text: &str, key: &str) -> Option<u64> {
    status_field(text, key)?.strip_suffix("kB")?.trim().parse().ok()
}

fn parse_status(text: &str) -> Option<MemoryLock> {
    Some(MemoryLock { locked_kib: kib(text, "VmLck")?, resident_kib: kib(text, "VmRSS")? })
}

/// `CAP_IPC_LOCK`'s bit in the capability sets (linux/capability.h).
const CAP_IPC_LOCK: u32 = 14;

/// Whether `CapEff` in a `/proc/self/status` text has `CAP_IPC_LOCK`.
fn has_ipc_lock(status: &str) -> Option<bool> {
    let eff = u64::from_str_radix(status_field(status, "CapEff")?, 16).ok()?;
    Some(eff & (1 << CAP_IPC_LOCK) != 0)
}

#[cfg(target_os = "linux")]
mod imp {
    use super::LockPrivilege;

    pub(super) fn privilege() -> std::io::Result<LockPrivilege> {
        let status = std::fs::read_to_string("/proc/self/status")?;
        let cap_ipc_lock = super::has_ipc_lock(&status).ok_or_else(|| std::io::Error::other("/proc/self/status has no CapEff"))?;
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit writes one rlimit into `lim`.
        if unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let limit_bytes = (lim.rlim_cur != libc::RLIM_INFINITY).then_some(lim.rlim_cur);
        Ok(LockPrivilege { limit_bytes, cap_ipc_lock })
    }

    pub(super) fn lock_all() -> std::io::Result<()> {
        // SAFETY: mlockall takes flags only.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 { Ok(()) } else { Err(std::io::Error::last_os_error()) }
    }

    pub(super) fn unlock_all() {
        // SAFETY: munlockall takes nothing.
        unsafe { libc::munlockall() };
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use super::LockPrivilege;

    pub(super) fn privilege() -> std::io::Result<LockPrivilege> {
        Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
    }

    pub(super) fn lock_all() -> std::io::Result<()> {
        Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
    }

    pub(super) fn unlock_all() {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_capability_or_an_unlimited_limit_may_lock() {
        // (limit, CAP_IPC_LOCK, refused with)
        for (limit_bytes, cap_ipc_lock, refused) in [
            (None, false, None),
            (None, true, None),
            (Some(8 << 20), true, None),
            (Some(0), true, None),
            (Some(8 << 20), false, Some("may lock only 8 MiB (RLIMIT_MEMLOCK)")),
            (Some(64 << 10), false, Some("may lock only 64 KiB (RLIMIT_MEMLOCK)")),
            (Some(4 << 30), false, Some("may lock only 4 GiB (RLIMIT_MEMLOCK)")),
            (Some(1000), false, Some("may lock only 1000 bytes (RLIMIT_MEMLOCK)")),
        ] {
            let p = LockPrivilege { limit_bytes, cap_ipc_lock };
            let got = refusal(p).map(|e| e.to_string());
            match (refused, got) {
                (None, None) => {}
                (Some(want), Some(m)) => {
                    assert!(m.starts_with("--lock-memory: ") && m.contains(want), "{p:?}: {m}");
                    for fix in ["ulimit -l unlimited", "LimitMEMLOCK=infinity", "CAP_IPC_LOCK"] {
                        assert!(m.contains(fix), "{p:?}: {m} lacks {fix}");
                    }
                }
                (want, got) => panic!("{p:?}: expected {want:?}, got {got:?}"),
            }
        }
    }

    #[test]
    fn status_fields_are_read() {
        let status = "Name:\ttacsushi\nVmLck:\t   20480 kB\nVmRSS:\t   21000 kB\nCapEff:\t000001fffeffffff\n";
        assert_eq!(parse_status(status), Some(MemoryLock { locked_kib: 20480, resident_kib: 21000 }));
        assert_eq!(has_ipc_lock(status), Some(true));
        assert_eq!(has_ipc_lock("CapEff:\t0000000000000000\n"), Some(false));
        assert_eq!(has_ipc_lock("CapEff:\t0000000000004000\n"), Some(true));
        assert_eq!(has_ipc_lock("CapEff:\t0000000000003fff\n"), Some(false));
        assert_eq!(parse_status("VmRSS:\t1 kB\n"), None);
    }

    // The real call runs in a child process (executor/tests/realtime_cli.rs:
    // lock_memory_locks_or_is_refused_as_the_privilege_says), not here: mlockall
    // here would lock every other test's memory in this process too.
}
