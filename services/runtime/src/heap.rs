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
//! from the heap and to keep up to 1 GiB of freed memory per arena (glibc
//! has one arena per thread that allocates concurrently, up to eight per
//! core): a process then holds the pages of its largest evaluation, a few
//! MB more resident on this project's maps and two cores, and reuses them.
//! Where memory is scarce and threads many, `MALLOC_ARENA_MAX` bounds the
//! arenas. It changes where memory comes from, never a value computed in
//! it. See ARCHITECTURE ("The heap keeps freed memory") for the figures.

/// Largest block glibc serves from the heap rather than from its own `mmap`
/// (glibc's own limit on 64-bit targets, which are the only ones set).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free memory at the top of an arena that glibc keeps rather than returns.
pub const TRIM_THRESHOLD: usize = 1 << 30;

/// Set to `system` to leave glibc's malloc as it comes (how the policy was
/// measured against the default).
pub const ENV_SWITCH: &str = "TOPONET_HEAP";

/// What [`keep_freed_memory`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeapPolicy {
    /// The thresholds are set.
    Set,
    /// Left alone: `TOPONET_HEAP=system`, or the environment tunes these
    /// thresholds itself (a `glibc.malloc.` entry in `GLIBC_TUNABLES`, or
    /// `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`,
    /// `MALLOC_TOP_PAD_`), and the user's choice wins.
    LeftToEnvironment,
    /// Not glibc on a 64-bit target: the allocator keeps its own policy.
    Unsupported,
    /// glibc refused a value.
    Refused,
}

/// Whether the environment decides the heap (see
/// [`HeapPolicy::LeftToEnvironment`]).
fn environment_decides() -> bool {
    let var = |v: &str| std::env::var(v).ok();
    var(ENV_SWITCH).is_some_and(|v| v == "system")
        || var("GLIBC_TUNABLES").is_some_and(|t| t.contains("glibc.malloc."))
        || [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_TOP_PAD_",
        ]
        .iter()
        .any(|v| std::env::var_os(v).is_some())
}

/// Sets the heap policy above. Call it early in `main`, before the heavy
/// work: the CLI does before anything else, the services first thing in
/// [`crate::cli::serve`] (tokio's threads exist by then, and see the
/// values from their next allocation on). The router does no evaluation
/// and leaves the heap alone. Idempotent.
pub fn keep_freed_memory() -> HeapPolicy {
    if environment_decides() {
        return HeapPolicy::LeftToEnvironment;
    }
    set_thresholds()
}

#[cfg(all(target_os = "linux", target_env = "gnu", target_pointer_width = "64"))]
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
        // SAFETY: `int mallopt(int, int)` is glibc's, defined for these
        // parameters and any non-negative value (it returns 0 to refuse).
        // It only stores two tuning values; a thread allocating meanwhile
        // reads either the old or the new one, which affects no memory's
        // validity, only where a later block comes from.
        unsafe { mallopt(param, value) == 1 }
    };
    if set(M_MMAP_THRESHOLD, MMAP_THRESHOLD) && set(M_TRIM_THRESHOLD, TRIM_THRESHOLD) {
        HeapPolicy::Set
    } else {
        HeapPolicy::Refused
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu", target_pointer_width = "64")))]
fn set_thresholds() -> HeapPolicy {
    HeapPolicy::Unsupported
}

#[cfg(all(
    test,
    target_os = "linux",
    target_env = "gnu",
    target_pointer_width = "64"
))]
mod tests {
    use super::*;

    /// Resident memory of this process, from `VmRSS` in `/proc/self/status`.
    fn resident_bytes() -> usize {
        let status = std::fs::read_to_string("/proc/self/status").unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
        let kb: usize = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        kb * 1024
    }

    #[test]
    fn freed_blocks_stay_resident_for_the_next_evaluation() {
        if environment_decides() {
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
        let block = std::hint::black_box(vec![7u8; len]);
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
