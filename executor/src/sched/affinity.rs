//! `--servo-cpu K`: the servo thread alone on CPU K, the threads beside it
//! on the others.
//!
//! A thread inherits its creator's CPU mask, and the recorder's threads are
//! spawned by the servo thread mid-run; so pinning the servo thread would
//! pin them to K too. [`ServoCpu::pin_current_thread`] therefore records, on
//! the servo thread, the CPUs the others may use, and [`super::Background`]
//! (created on the spawning thread, entered on the new one) moves a helper
//! thread there. Threads started before the pin (the ROS driver's, a
//! teleop landmark reader) keep the process's mask.

use std::cell::RefCell;
use std::fmt;

/// A set of CPU numbers, sorted, as `sched_setaffinity` takes them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CpuSet(Vec<usize>);

impl CpuSet {
    /// The set of these CPUs (any order, duplicates ignored).
    pub fn of(cpus: impl IntoIterator<Item = usize>) -> Self {
        let mut v: Vec<usize> = cpus.into_iter().collect();
        v.sort_unstable();
        v.dedup();
        Self(v)
    }

    /// Whether `cpu` is in the set.
    pub fn contains(&self, cpu: usize) -> bool {
        self.0.binary_search(&cpu).is_ok()
    }

    /// The set less `cpu`.
    pub fn without(&self, cpu: usize) -> Self {
        Self(self.0.iter().copied().filter(|&c| c != cpu).collect())
    }

    /// Number of CPUs.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The CPUs, ascending.
    pub fn cpus(&self) -> &[usize] {
        &self.0
    }
}

/// As the kernel lists CPUs (`Cpus_allowed_list`): `0-3,6`; `none` when empty.
impl fmt::Display for CpuSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return f.write_str("none");
        }
        let mut first = true;
        let mut i = 0;
        while i < self.0.len() {
            let start = self.0[i];
            let mut end = start;
            while i + 1 < self.0.len() && self.0[i + 1] == end + 1 {
                i += 1;
                end = self.0[i];
            }
            if !first {
                f.write_str(",")?;
            }
            first = false;
            if end == start {
                write!(f, "{start}")?
            } else {
                write!(f, "{start}-{end}")?
            }
            i += 1;
        }
        Ok(())
    }
}

impl serde::Serialize for CpuSet {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.0.serialize(s)
    }
}

/// `--servo-cpu` refused.
#[derive(Debug, thiserror::Error)]
pub enum AffinityError {
    /// K is outside the CPUs the process may use.
    #[error(
        "--servo-cpu {cpu}: CPU {cpu} is not one this process may run on (allowed: {allowed}); pick one of those, or \
         widen the set (taskset -c, CPUAffinity= in the systemd unit, the container's cpuset)"
    )]
    NotAllowed {
        /// The CPU asked for.
        cpu: usize,
        /// The process's allowed set.
        allowed: CpuSet,
    },
    /// K is the only CPU the process may use: the recorder would share it.
    #[error(
        "--servo-cpu {cpu}: CPU {cpu} is the only one this process may run on, so the recorder and the network would \
         share it with the servo thread; allow at least two CPUs (taskset -c, CPUAffinity= in the systemd unit, the \
         container's cpuset) or leave --servo-cpu out"
    )]
    OnlyCpu {
        /// The CPU asked for.
        cpu: usize,
    },
    /// The system call failed.
    #[error("--servo-cpu {cpu}: cannot {what}: {source}")]
    Os {
        /// The CPU asked for.
        cpu: usize,
        /// What was being done.
        what: &'static str,
        /// The kernel's answer.
        source: std::io::Error,
    },
}

/// The servo thread's CPU and the CPUs left to the threads beside it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServoCpu {
    cpu: usize,
    allowed: CpuSet,
}

impl ServoCpu {
    /// Checks `cpu` against `allowed` (the CPUs the process may use): it
    /// must be one of them, and not the only one.
    pub fn plan(cpu: usize, allowed: &CpuSet) -> Result<Self, AffinityError> {
        if !allowed.contains(cpu) {
            return Err(AffinityError::NotAllowed { cpu, allowed: allowed.clone() });
        }
        if allowed.len() == 1 {
            return Err(AffinityError::OnlyCpu { cpu });
        }
        Ok(Self { cpu, allowed: allowed.clone() })
    }

    /// [`Self::plan`] against the calling thread's allowed CPUs.
    pub fn for_current_thread(cpu: usize) -> Result<Self, AffinityError> {
        let allowed = imp::get().map_err(|source| AffinityError::Os { cpu, what: "read the allowed CPUs", source })?;
        Self::plan(cpu, &allowed)
    }

    /// The servo thread's CPU.
    pub fn cpu(&self) -> usize {
        self.cpu
    }

    /// The CPUs of the threads beside the servo loop: the allowed set less K.
    pub fn others(&self) -> CpuSet {
        self.allowed.without(self.cpu)
    }

    /// Pins the calling thread (the servo thread) to the CPU, reads it back,
    /// and makes [`super::Background`]s created on this thread go to
    /// [`Self::others`]. Undone when the returned guard drops.
    pub fn pin_current_thread(&self) -> Result<PinnedServo, AffinityError> {
        let os = |what, source| AffinityError::Os { cpu: self.cpu, what, source };
        let before = imp::get().map_err(|e| os("read the servo thread's CPUs", e))?;
        imp::set(&CpuSet::of([self.cpu])).map_err(|e| os("pin the servo thread", e))?;
        let servo_thread = imp::get().map_err(|e| os("read the servo thread's CPUs back", e))?;
        let others = self.others();
        BESIDE.with(|b| *b.borrow_mut() = Some(others.clone()));
        Ok(PinnedServo { before, report: Pinned { cpu: self.cpu, servo_thread, others } })
    }
}

thread_local! {
    /// On a pinned servo thread: where the threads it spawns go.
    static BESIDE: RefCell<Option<CpuSet>> = const { RefCell::new(None) };
}

/// The CPUs a helper spawned by the calling thread should use: `Some` on a
/// pinned servo thread.
pub(super) fn beside_current_thread() -> Option<CpuSet> {
    BESIDE.with(|b| b.borrow().clone())
}

/// Moves the calling thread to `cpus` (best effort: a refusal leaves it).
pub(super) fn move_current_thread(cpus: &CpuSet) {
    if let Err(e) = imp::set(cpus) {
        tracing::warn!(cpus = %cpus, error = %e, "cannot move a thread off the servo CPU");
    }
}

/// The calling thread's CPUs as the kernel reports them.
pub fn current_thread_cpus() -> std::io::Result<CpuSet> {
    imp::get()
}

/// The servo thread pinned; dropping it gives the thread back its CPUs.
#[derive(Debug)]
pub struct PinnedServo {
    before: CpuSet,
    report: Pinned,
}

impl PinnedServo {
    /// What the kernel took, for the summary.
    pub fn report(&self) -> &Pinned {
        &self.report
    }
}

impl Drop for PinnedServo {
    fn drop(&mut self) {
        BESIDE.with(|b| *b.borrow_mut() = None);
        let _ = imp::set(&self.before);
    }
}

/// `--servo-cpu` as the kernel took it (the run summary's `servo_cpu`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Pinned {
    /// The CPU asked for.
    pub cpu: usize,
    /// The servo thread's CPUs, read back (`[cpu]` when the pin took).
    pub servo_thread: CpuSet,
    /// The CPUs the recorder's and the network's threads were given.
    pub others: CpuSet,
}

impl fmt::Display for Pinned {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "servo thread on CPU {} (read back: {}), recorder and network on {}", self.cpu, self.servo_thread, self.others)
    }
}

#[cfg(target_os = "linux")]
mod imp {
    use super::CpuSet;

    fn setsize() -> usize {
        libc::CPU_SETSIZE as usize
    }

    pub(super) fn get() -> std::io::Result<CpuSet> {
        // SAFETY: cpu_set_t is plain bits; all zeros is the empty set.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        // SAFETY: the kernel writes at most size_of::<cpu_set_t>() bytes into
        // `set`; pid 0 is the calling thread.
        let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
        if r != 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: CPU_ISSET reads a bit of `set`, i < CPU_SETSIZE.
        Ok(CpuSet::of((0..setsize()).filter(|&i| unsafe { libc::CPU_ISSET(i, &set) })))
    }

    pub(super) fn set(cpus: &CpuSet) -> std::io::Result<()> {
        // SAFETY: as in `get`.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &c in cpus.cpus() {
            if c >= setsize() {
                return Err(std::io::Error::from_raw_os_error(libc::EINVAL));
            }
            // SAFETY: c < CPU_SETSIZE.
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        // SAFETY: the kernel reads size_of::<cpu_set_t>() bytes of `set`; pid 0 is the calling thread.
        let r = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
        if r == 0 { Ok(()) } else { Err(std::io::Error::last_os_error()) }
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use super::CpuSet;

    pub(super) fn get() -> std::io::Result<CpuSet> {
        Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
    }

    pub(super) fn set(_: &CpuSet) -> std::io::Result<()> {
        Err(std::io::Error::from(std::io::ErrorKind::Unsupported))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_sets_print_as_the_kernel_lists_them() {
        for (cpus, shown) in [
            (vec![], "none"),
            (vec![0], "0"),
            (vec![0, 1], "0-1"),
            (vec![3, 0, 1, 2, 6], "0-3,6"),
            (vec![1, 3, 5], "1,3,5"),
            (vec![0, 2, 3, 4, 7, 8, 8], "0,2-4,7-8"),
        ] {
            assert_eq!(CpuSet::of(cpus.clone()).to_string(), shown, "{cpus:?}");
        }
    }

    #[test]
    fn the_servo_cpu_leaves_the_others_to_the_helpers() {
        // (allowed, K, the helpers' CPUs)
        for (allowed, cpu, others) in
            [(vec![0, 1], 1, vec![0]), (vec![0, 1], 0, vec![1]), (vec![0, 1, 2, 3], 2, vec![0, 1, 3]), (vec![4, 6, 7], 6, vec![4, 7])]
        {
            let plan = ServoCpu::plan(cpu, &CpuSet::of(allowed.clone())).unwrap_or_else(|e| panic!("{allowed:?} {cpu}: {e}"));
            assert_eq!(plan.cpu(), cpu);
            assert_eq!(plan.others(), CpuSet::of(others), "{allowed:?} {cpu}");
        }
    }

    #[test]
    fn a_cpu_outside_the_allowed_set_or_the_only_one_is_refused_naming_the_set() {
        for (allowed, cpu, want) in [
            (vec![0, 1], 2, "CPU 2 is not one this process may run on (allowed: 0-1)"),
            (vec![0, 1, 2, 3, 6], 5, "CPU 5 is not one this process may run on (allowed: 0-3,6)"),
            (vec![1], 0, "CPU 0 is not one this process may run on (allowed: 1)"),
            (vec![3], 3, "CPU 3 is the only one this process may run on"),
        ] {
            let e = ServoCpu::plan(cpu, &CpuSet::of(allowed.clone())).expect_err("refused").to_string();
            assert!(e.starts_with(&format!("--servo-cpu {cpu}: ")) && e.contains(want), "{allowed:?} {cpu}: {e}");
            assert!(e.contains("taskset -c") && e.contains("CPUAffinity="), "{e}");
        }
    }

    /// On the machine's own CPUs (any process may move its threads within
    /// its allowed set): the servo thread reads back K, a helper created on
    /// it runs on the others, and the pin is undone on drop.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_pinned_servo_thread_reads_back_its_cpu_and_its_helpers_run_elsewhere() {
        std::thread::spawn(|| {
            let allowed = current_thread_cpus().expect("affinity");
            let Some(&cpu) = allowed.cpus().last() else { panic!("no CPU allowed") };
            let plan = match ServoCpu::plan(cpu, &allowed) {
                Ok(plan) => plan,
                // One CPU: the refusal is the outcome (checked above).
                Err(AffinityError::OnlyCpu { .. }) => return,
                Err(e) => panic!("{e}"),
            };
            let pinned = plan.pin_current_thread().expect("pin");
            assert_eq!(pinned.report().servo_thread, CpuSet::of([cpu]));
            assert_eq!(current_thread_cpus().expect("affinity"), CpuSet::of([cpu]));
            let helper = super::super::Background::new(10);
            let (inherited, moved) = std::thread::spawn(move || {
                let inherited = current_thread_cpus().expect("affinity");
                helper.enter();
                (inherited, current_thread_cpus().expect("affinity"))
            })
            .join()
            .expect("helper");
            assert_eq!(inherited, CpuSet::of([cpu]), "a new thread inherits the servo CPU until it enters the background");
            assert_eq!(moved, allowed.without(cpu));
            drop(pinned);
            assert_eq!(current_thread_cpus().expect("affinity"), allowed);
            assert_eq!(beside_current_thread(), None);
        })
        .join()
        .expect("test thread");
    }
}
