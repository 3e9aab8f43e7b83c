//! Per-thread reuse of large `f64` work buffers.
//!
//! The place network's full activations are hundreds of MB per chunk; fresh
//! `Vec`s of that size cost a page fault per 4 KiB every call (the kernel
//! zeroes each page, then we zero or overwrite it again). Rayon's workers
//! live as long as the pool, so handing buffers back to a thread-local free
//! list makes the second and later calls fault-free. Buffers stay allocated
//! for the life of the thread (bounded by [`MAX_KEPT`] per thread).

use std::cell::RefCell;

/// At most this many buffers are kept per thread.
const MAX_KEPT: usize = 8;

thread_local! {
    static FREE: RefCell<Vec<Vec<f64>>> = const { RefCell::new(Vec::new()) };
}

/// A buffer of `len` elements whose contents are unspecified (stale data
/// from an earlier use); the caller must write before reading.
pub(crate) fn take(len: usize) -> Vec<f64> {
    let mut v = best_fit(len, Vec::capacity);
    if v.len() > len {
        v.truncate(len);
    } else {
        v.resize(len, 0.0);
    }
    v
}

/// Like [`take`], but the buffer may be longer than `len` (it keeps the
/// length it had): only what was never written before is zero-filled, not
/// whatever a shorter use cut off. For callers that index it by offsets.
pub(crate) fn take_at_least(len: usize) -> Vec<f64> {
    let mut v = best_fit(len, Vec::len);
    if v.len() < len {
        v.resize(len, 0.0);
    }
    v
}

/// Takes from this thread's free list the buffer of least `size` at least
/// `len`, else the one of largest capacity, else a new empty one.
fn best_fit(len: usize, size: fn(&Vec<f64>) -> usize) -> Vec<f64> {
    FREE.with(|f| {
        let mut f = f.borrow_mut();
        let fit = (0..f.len())
            .filter(|&i| size(&f[i]) >= len)
            .min_by_key(|&i| size(&f[i]))
            .or_else(|| (0..f.len()).max_by_key(|&i| f[i].capacity()));
        fit.map(|i| f.swap_remove(i)).unwrap_or_default()
    })
}

/// Returns a buffer to this thread's free list.
pub(crate) fn give(v: Vec<f64>) {
    if v.capacity() == 0 {
        return;
    }
    FREE.with(|f| {
        let mut f = f.borrow_mut();
        if f.len() < MAX_KEPT {
            f.push(v);
        } else if let Some(i) = (0..f.len()).min_by_key(|&i| f[i].capacity())
            && f[i].capacity() < v.capacity()
        {
            f[i] = v;
        }
    });
}
