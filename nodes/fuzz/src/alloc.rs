//! A counting allocator: per thread, the live bytes, their peak and the largest single request
//! since [`measure`] began — what checks that no input makes a reader allocate past its bound.
//! A binary (or test) that wants the counts installs it: `#[global_allocator] static A:
//! Counting = Counting;`. Without it the counts stay 0 and [`installed`] says so.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

pub struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static SEEN: Cell<bool> = const { Cell::new(false) };
}

fn grow(n: usize) {
    let _ = LIVE.try_with(|l| {
        let v = l.get() + n as isize;
        l.set(v);
        let _ = PEAK.try_with(|p| p.set(p.get().max(v)));
    });
    let _ = LARGEST.try_with(|m| m.set(m.get().max(n)));
    let _ = SEEN.try_with(|s| s.set(true));
}

fn shrink(n: usize) {
    let _ = LIVE.try_with(|l| l.set(l.get() - n as isize));
}

// SAFETY: every call is forwarded to the system allocator unchanged; only counters change.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            grow(l.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(l) };
        if !p.is_null() {
            grow(l.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        shrink(l.size());
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            shrink(l.size());
            grow(new);
        }
        q
    }
}

/// What a call allocated on this thread: its peak above what was live before, and its largest
/// single request (bytes).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Usage {
    pub peak_bytes: u64,
    pub largest_bytes: u64,
}

/// Run `f`, counting its allocations on this thread.
pub fn measure<R>(f: impl FnOnce() -> R) -> (R, Usage) {
    let before = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(before));
    LARGEST.with(|m| m.set(0));
    let r = f();
    let peak = PEAK.with(|p| p.get());
    let usage = Usage {
        peak_bytes: (peak - before).max(0) as u64,
        largest_bytes: LARGEST.with(|m| m.get()) as u64,
    };
    (r, usage)
}

/// Whether the counting allocator is this process's (it has seen an allocation on this thread).
pub fn installed() -> bool {
    let _ = Box::new(0u8);
    SEEN.with(|s| s.get())
}
