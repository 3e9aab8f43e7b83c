//! The heap policy of a long-running inference process.
//!
//! Every evaluation of the parts of a map allocates the engine's buffers
//! afresh: per template, a few MB of node values and adjoints for the batch.
//! glibc's malloc serves blocks that large from fresh `mmap`s (its threshold
//! starts at 128 KiB and only rises with what has been freed), and it
//! returns freed memory at the top of the heap to the kernel once more than
//! its trim threshold is free. Either way the next evaluation takes a page
//! fault on every page it writes, and the kernel zeroes it first. On the
//! 160-node benchmark map that was a third of the time of all marginals.
//!
//! [`keep_freed_memory`] therefore tells glibc to serve blocks up to 32 MiB
//! from the heap and to keep up to 1 GiB of freed memory: a process then
//! holds the pages of its largest evaluation (a few MB more resident) and
//! reuses them. It changes where memory comes from, never a value computed
//! in it. See ARCHITECTURE ("The heap keeps freed memory") for the figures.

/// Largest block glibc serves from the heap rather than from its own `mmap`.
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free memory at the top of the heap that glibc keeps rather than returns.
pub const TRIM_THRESHOLD: usize = 1 << 30;

/// What [`keep_freed_memory`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeapPolicy {
    /// The thresholds are set.
    Set,
    /// The environment sets glibc's malloc itself (`GLIBC_TUNABLES` or a
    /// `MALLOC_*_` variable), so it was left alone: that is how to measure
    /// or undo the policy.
    LeftToEnvironment,
    /// Not glibc: the allocator keeps its own policy.
    Unsupported,
    /// glibc refused a value.
    Refused,
}

/// Variables through which a user sets glibc's malloc; any of them set
/// means the user decides.
const ENVIRONMENT: [&str; 4] = [
    "GLIBC_TUNABLES",
    "MALLOC_MMAP_THRESHOLD_",
    "MALLOC_TRIM_THRESHOLD_",
    "MALLOC_TOP_PAD_",
];

/// Sets the heap policy above. Call it early in `main`, before the heavy
/// work (every TopoNet binary does; the services in [`crate::cli::serve`]).
/// Idempotent.
pub fn keep_freed_memory() -> HeapPolicy {
    if ENVIRONMENT.iter().any(|v| std::env::var_os(v).is_some()) {
        return HeapPolicy::LeftToEnvironment;
    }
    set_thresholds()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn set_thresholds() -> HeapPolicy {
    use std::ffi::c_int;
    unsafe extern "C" {
        fn mallopt(param: c_int, value: c_int) -> c_int;
    }
    // glibc's <malloc.h>.
    const M_TRIM_THRESHOLD: c_int = -1;
    const M_MMAP_THRESHOLD: c_int = -3;
    let set = |param, value: usize| {
        let value = c_int::try_from(value).unwrap_or(c_int::MAX);
        // SAFETY: mallopt only changes two of glibc malloc's tuning
        // parameters, under malloc's own lock; it is defined for these
        // parameters and any non-negative value (it returns 0 to refuse).
        unsafe { mallopt(param, value) == 1 }
    };
    if set(M_MMAP_THRESHOLD, MMAP_THRESHOLD) && set(M_TRIM_THRESHOLD, TRIM_THRESHOLD) {
        HeapPolicy::Set
    } else {
        HeapPolicy::Refused
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set_thresholds() -> HeapPolicy {
    HeapPolicy::Unsupported
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Resident memory of this process, from `/proc/self/statm`.
    fn resident_bytes() -> usize {
        let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
        let pages: usize = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
        pages * 4096
    }

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn freed_blocks_stay_resident_for_the_next_evaluation() {
        if ENVIRONMENT.iter().any(|v| std::env::var_os(v).is_some()) {
            assert_eq!(keep_freed_memory(), HeapPolicy::LeftToEnvironment);
            return;
        }
        assert_eq!(keep_freed_memory(), HeapPolicy::Set);
        assert_eq!(keep_freed_memory(), HeapPolicy::Set, "idempotent");
        // A block like a batch's node values, written and freed: with the
        // policy it is heap memory kept for the next one; glibc's default
        // would have unmapped it (and the next write would fault again).
        let len = 24 << 20;
        let before = resident_bytes();
        let block = vec![7u8; len];
        assert!(block.iter().step_by(4096).all(|&b| b == 7));
        drop(block);
        let after = resident_bytes();
        assert!(
            after >= before + len * 3 / 4,
            "{} MiB resident before the block, {} MiB after it was freed",
            before >> 20,
            after >> 20
        );
    }
}
