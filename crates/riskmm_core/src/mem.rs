//! Fallible sizes and allocations shared by the ops: every size product is checked and every
//! buffer whose size a caller controls is allocated fallibly, so an absurd size is an
//! [`Error::OutOfMemory`] (→ `MemoryError`) instead of an overflow panic or an allocator abort.

use crate::error::{Error, Result};

/// `a · b`, or `OutOfMemory` naming what the product sizes (an output that large cannot exist).
pub(crate) fn size_mul(a: usize, b: usize, what: &str) -> Result<usize> {
    a.checked_mul(b).ok_or_else(|| {
        Error::OutOfMemory(format!(
            "{what}: {a} × {b} elements overflow the address space"
        ))
    })
}

/// The product of `dims` (the element count of a shape), or `None` if it overflows.
pub(crate) fn shape_len(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// An empty `Vec` with room for `n` values, or `OutOfMemory` (capacity overflow included)
/// instead of an abort.
pub(crate) fn try_with_capacity<T>(n: usize, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        Error::OutOfMemory(format!(
            "cannot allocate {n} values of {} bytes for {what}",
            std::mem::size_of::<T>()
        ))
    })?;
    Ok(v)
}

/// [`try_with_capacity`] for a large output that is written once, in full, before it is read:
/// its buffer is advised to use transparent huge pages (see [`advise_huge_pages`]).
pub(crate) fn try_with_capacity_huge<T>(n: usize, what: &str) -> Result<Vec<T>> {
    let mut v = try_with_capacity(n, what)?;
    advise_huge_pages(v.as_mut_ptr() as *mut u8, n * std::mem::size_of::<T>());
    Ok(v)
}

/// `n` copies of `value`, or `OutOfMemory`.
pub(crate) fn try_filled<T: Clone>(n: usize, value: T, what: &str) -> Result<Vec<T>> {
    let mut v = try_with_capacity(n, what)?;
    v.resize(n, value);
    Ok(v)
}

/// Asks Linux to back a large, not yet touched buffer with transparent huge pages. The outputs are
/// tens to hundreds of MB written once; with 4 KiB pages the page faults dominate the whole op
/// (measured: ~3/4 of a 20-cloud batch), with 2 MiB pages they are ~500× fewer. Advisory only:
/// if THP is off or the call fails, nothing changes.
#[cfg(target_os = "linux")]
fn advise_huge_pages(ptr: *mut u8, len: usize) {
    const HUGE: usize = 2 << 20;
    if len < 2 * HUGE {
        return;
    }
    let start = (ptr as usize).div_ceil(HUGE) * HUGE;
    let end = (ptr as usize + len) / HUGE * HUGE;
    if end > start {
        // SAFETY: [start, end) lies inside the allocation just made; madvise(MADV_HUGEPAGE)
        // changes no contents and no mapping, only how future faults are served.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_ptr: *mut u8, _len: usize) {}

/// Element types whose all-zero bit pattern is the value 0 (so a zeroed allocation is a valid,
/// zero-filled buffer of them).
pub(crate) trait ZeroBits: Copy {}
impl ZeroBits for f32 {}
impl ZeroBits for f64 {}
impl ZeroBits for i32 {}
impl ZeroBits for i64 {}
impl ZeroBits for u8 {}
impl ZeroBits for bool {}

/// A zeroed `Vec<T>` of length `n`, or `OutOfMemory` instead of an abort.
///
/// Uses the allocator's zeroed allocation (calloc): large buffers come as lazily zeroed pages,
/// so the zeroing happens on first touch inside the parallel pass that fills them instead of in
/// one serial pass over the whole output.
pub(crate) fn alloc_zeroed<T: ZeroBits>(n: usize, what: &str) -> Result<Vec<T>> {
    if n == 0 || std::mem::size_of::<T>() == 0 {
        return Ok(Vec::new());
    }
    let oom = || {
        Error::OutOfMemory(format!(
            "cannot allocate {n} values of {} bytes for {what}",
            std::mem::size_of::<T>()
        ))
    };
    let layout = std::alloc::Layout::array::<T>(n).map_err(|_| oom())?;
    // SAFETY: `layout` has non-zero size. A non-null result is a zeroed allocation of exactly
    // `n` T (all-zero bits are 0 for every `ZeroBits` type) with the global allocator's layout
    // for `Vec<T>`, so `from_raw_parts(ptr, n, n)` is valid and the Vec frees it with the same
    // layout.
    unsafe {
        let ptr = std::alloc::alloc_zeroed(layout) as *mut T;
        if ptr.is_null() {
            return Err(oom());
        }
        advise_huge_pages(ptr as *mut u8, layout.size());
        Ok(Vec::from_raw_parts(ptr, n, n))
    }
}
