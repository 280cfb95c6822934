//! A global allocator for processes with a real-time thread: the system allocator, plus a
//! per-thread cache of small blocks on the threads that turn it on.
//!
//! Why: iceoryx2 0.10 allocates one small shared-state block (an `Arc`) per sample loan and
//! frees it at `send`, so every publish is one malloc and one free. In the 1 kHz loop that is
//! a possible lock, page fault or syscall inside the system allocator. With the cache on, the
//! block freed at `send` is kept and handed back at the next loan: after the first few periods
//! the loop never calls into the system allocator (tests/node.rs counts those calls).
//!
//! Blocks are cached per thread, by power-of-two size class (16 B … 2 KiB, alignment ≤ 16), at
//! most [`SLOTS`] per class; a block only enters a class it is large enough for (checked with
//! `malloc_usable_size`), so a block allocated elsewhere can be cached safely. Threads that do
//! not turn the cache on see the plain system allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};

const CLASSES: usize = 8; // 16, 32, …, 2048 bytes
const MAX_SIZE: usize = 16 << (CLASSES - 1);
/// Cached blocks per size class and thread.
pub const SLOTS: usize = 32;

struct Cache {
    blocks: [[*mut u8; SLOTS]; CLASSES],
    len: [usize; CLASSES],
}

thread_local! {
    static ENABLED: Cell<bool> = const { Cell::new(false) };
    // allocations the system allocator served on this thread while the cache was on
    static SYSTEM_CALLS: Cell<u64> = const { Cell::new(0) };
    static CACHE: UnsafeCell<Cache> = const {
        UnsafeCell::new(Cache { blocks: [[std::ptr::null_mut(); SLOTS]; CLASSES], len: [0; CLASSES] })
    };
}

/// The allocator: install with `#[global_allocator] static A: RtAlloc = RtAlloc;`.
pub struct RtAlloc;

/// Turn the cache on for the calling thread (the RT loop, after its set-up).
pub fn enable_for_this_thread() {
    let _ = ENABLED.try_with(|e| e.set(true));
}

/// Allocations the system allocator served on this thread since the cache was turned on.
pub fn system_allocations_here() -> u64 {
    SYSTEM_CALLS.try_with(|c| c.get()).unwrap_or(0)
}

fn class_of(l: &Layout) -> Option<usize> {
    if l.align() > 16 || l.size() > MAX_SIZE {
        return None;
    }
    let size = l.size().max(16).next_power_of_two();
    Some(size.trailing_zeros() as usize - 4)
}

fn enabled() -> bool {
    ENABLED.try_with(|e| e.get()).unwrap_or(false)
}

unsafe impl GlobalAlloc for RtAlloc {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if enabled() {
            if let Some(c) = class_of(&l) {
                let hit = CACHE
                    .try_with(|cache| {
                        // SAFETY: the cache is this thread's own; nothing else borrows it here
                        let cache = unsafe { &mut *cache.get() };
                        if cache.len[c] > 0 {
                            cache.len[c] -= 1;
                            Some(cache.blocks[c][cache.len[c]])
                        } else {
                            None
                        }
                    })
                    .ok()
                    .flatten();
                if let Some(p) = hit {
                    return p;
                }
                let _ = SYSTEM_CALLS.try_with(|n| n.set(n.get() + 1));
                // the whole class size, so that the block can serve any request of its class
                // SAFETY: a valid non-zero layout (class sizes are 16 B … 2 KiB, align 16)
                return unsafe { System.alloc(Layout::from_size_align_unchecked(16 << c, 16)) };
            }
            let _ = SYSTEM_CALLS.try_with(|n| n.set(n.get() + 1));
        }
        unsafe { System.alloc(l) }
    }

    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if enabled() {
            if let Some(c) = class_of(&l) {
                // SAFETY: p came from the system allocator (directly or through this cache)
                let usable = unsafe { libc::malloc_usable_size(p as *mut libc::c_void) };
                if usable >= 16 << c {
                    let kept = CACHE
                        .try_with(|cache| {
                            // SAFETY: as above, this thread's own cache
                            let cache = unsafe { &mut *cache.get() };
                            if cache.len[c] < SLOTS {
                                cache.blocks[c][cache.len[c]] = p;
                                cache.len[c] += 1;
                                true
                            } else {
                                false
                            }
                        })
                        .unwrap_or(false);
                    if kept {
                        return;
                    }
                }
            }
        }
        // the system allocator frees by pointer (free(3)), whatever size the block was made with
        unsafe { System.dealloc(p, l) }
    }

    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if !enabled() {
            // calloc: large zeroed buffers come as fresh zero pages
            return unsafe { System.alloc_zeroed(l) };
        }
        let p = unsafe { self.alloc(l) };
        if !p.is_null() {
            unsafe { std::ptr::write_bytes(p, 0, l.size()) };
        }
        p
    }

    unsafe fn realloc(&self, p: *mut u8, l: Layout, new_size: usize) -> *mut u8 {
        if !enabled() {
            // realloc(3) grows in place where it can (any block, cached or not, is a malloc block)
            return unsafe { System.realloc(p, l, new_size) };
        }
        // SAFETY: the caller guarantees a valid new size for l's alignment
        let new = unsafe { Layout::from_size_align_unchecked(new_size, l.align()) };
        let q = unsafe { self.alloc(new) };
        if !q.is_null() {
            unsafe {
                std::ptr::copy_nonoverlapping(p, q, l.size().min(new_size));
                self.dealloc(p, l);
            }
        }
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_classes_cover_their_requests() {
        for size in 1..=MAX_SIZE {
            for align in [1, 2, 4, 8, 16] {
                let l = Layout::from_size_align(size, align).unwrap();
                let c = class_of(&l).unwrap();
                assert!(16 << c >= size && (c == 0 || 16 << (c - 1) < size.max(16)));
            }
        }
        assert!(class_of(&Layout::from_size_align(MAX_SIZE + 1, 8).unwrap()).is_none());
        assert!(class_of(&Layout::from_size_align(64, 32).unwrap()).is_none());
    }
}
