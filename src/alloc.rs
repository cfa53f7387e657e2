//! A global allocator that puts large allocations on transparent huge pages (Linux).
//!
//! The CPU backend gives every op a fresh output (`Vec<f32>`): DINOv2 ViT-L's fc1 writes a
//! `[1374, 4096]` f32 tensor (22.5 MB) 24 times per forward, and its GEMM streams 16 MiB of
//! weights. Every 4 KiB page of those buffers needs its own TLB entry (Zen 3: 64 in the L1
//! dTLB, 2048 in the L2), and the GEMM reads A in place six rows at a time, each row on its own
//! page (a 4 or 16 KiB stride), so its walks can outrun the TLB; a 2 MiB page covers 512 of
//! them. (No hardware counters on the hosts of this writing: the mechanism is inferred, the
//! gain is measured.) Most Linux distributions ship THP in `madvise` mode
//! (`/sys/kernel/mm/transparent_hugepage/enabled`), where only regions advised with
//! `MADV_HUGEPAGE` get huge pages, and the system allocator advises nothing.
//!
//! [`HugePageAlloc`] serves a request of at least [`HUGE_MIN`] bytes from [`System`] at a
//! 2 MiB alignment and advises the whole 2 MiB pages inside it before it is first touched (a
//! zeroed request is zeroed after the advice, so its first touch already faults in huge pages).
//! The blocks stay glibc's: freed and reused as before, so a reused block costs no page
//! faults, and an advised region keeps its huge pages when it is handed out again. Smaller
//! requests, alignments above 2 MiB and other systems go to [`System`] unchanged; so does
//! everything when `CONTACTGEN_NO_HUGEPAGES` is set (to anything but `0`; read once, at the
//! first large request, and fixed from then on, so that every block is freed with the layout it
//! was made with). The advice is a hint: a kernel with THP off (or `never`) gives 4 KiB pages
//! and nothing else changes.
//!
//! The `contactgen` binary installs it (`#[global_allocator]` in `src/main.rs`). A program that
//! embeds the library chooses its own allocator and may install this one the same way.
//! Measured in `docs/cpu-backend.md` ("Huge pages for the large buffers").
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU8, Ordering};

/// Requests of at least this many bytes are 2 MiB-aligned and advised (two huge pages: below
/// that, at most one aligned 2 MiB page would fit in the buffer).
pub const HUGE_MIN: usize = 4 << 20;
/// The huge page size of x86-64 and of aarch64 with 4 KiB base pages.
const HUGE_PAGE: usize = 2 << 20;

/// 0: not decided yet (the environment is read at the first large request), 1: large requests
/// advised, 2: everything plain [`System`]. Never changes once decided.
static MODE: AtomicU8 = AtomicU8::new(0);

/// Whether large requests are aligned and advised in this process: on Linux unless
/// `CONTACTGEN_NO_HUGEPAGES` is set. Decided at the first call and fixed from then on.
pub fn active() -> bool {
    match MODE.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let on = cfg!(target_os = "linux") && !env_off();
            // two threads deciding at once read the same environment and agree
            MODE.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
    }
}

/// `CONTACTGEN_NO_HUGEPAGES` is set to something other than `0` or the empty string; read with
/// `getenv`, which does not allocate (`std::env::var` would re-enter the allocator).
#[cfg(target_os = "linux")]
fn env_off() -> bool {
    // SAFETY: a NUL-terminated name; getenv returns NULL or a NUL-terminated string, which is
    // only read here, before this function returns.
    unsafe {
        let v = libc::getenv(c"CONTACTGEN_NO_HUGEPAGES".as_ptr());
        if v.is_null() {
            return false;
        }
        let first = *v as u8;
        !(first == 0 || (first == b'0' && *v.add(1) == 0))
    }
}

#[cfg(not(target_os = "linux"))]
fn env_off() -> bool {
    true
}

/// The global allocator of the module doc.
pub struct HugePageAlloc;

/// The layout a request is served with: 2 MiB-aligned if it is large and the mode is on.
/// Decided from the layout and the fixed mode alone, so that `dealloc` frees a block with the
/// layout its `alloc` made it with.
fn served(layout: Layout) -> Option<Layout> {
    if layout.size() >= HUGE_MIN && layout.align() < HUGE_PAGE && active() {
        Layout::from_size_align(layout.size(), HUGE_PAGE).ok()
    } else {
        None
    }
}

/// Advise the whole 2 MiB pages of `ptr .. ptr + size` (`ptr` 2 MiB-aligned) `MADV_HUGEPAGE`;
/// the partial page at the end stays in 4 KiB pages, so no huge page reaches past the block.
#[cfg(target_os = "linux")]
fn advise(ptr: *mut u8, size: usize) {
    let len = size / HUGE_PAGE * HUGE_PAGE;
    if len > 0 {
        // SAFETY: the range lies inside a block the caller owns; the advice does not change
        // its contents (a hint, refused harmlessly where THP is compiled out).
        unsafe {
            libc::madvise(ptr as *mut libc::c_void, len, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise(_ptr: *mut u8, _size: usize) {}

// SAFETY: every block is `System`'s, allocated and freed with the same layout (`served` gives the
// same answer for a block's `alloc` and its `dealloc`: same layout, fixed mode); a 2 MiB
// alignment satisfies any smaller requested one. `madvise(MADV_HUGEPAGE)` keeps the contents.
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded under the caller's contract (non-zero size)
        unsafe {
            match served(layout) {
                Some(l) => {
                    let p = System.alloc(l);
                    if !p.is_null() {
                        advise(p, l.size());
                    }
                    p
                }
                None => System.alloc(layout),
            }
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as `alloc`; the block is `layout.size()` bytes long
        unsafe {
            if served(layout).is_none() {
                return System.alloc_zeroed(layout);
            }
            let p = self.alloc(layout);
            if !p.is_null() {
                // after the advice, so that fresh pages fault in as huge pages
                std::ptr::write_bytes(p, 0, layout.size());
            }
            p
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was made by this allocator with `layout` (the caller's contract)
        unsafe { System.dealloc(ptr, served(layout).unwrap_or(layout)) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller's contract; a block whose serving layout does not change (both
        // small: the common growth of small vectors) is `System`'s realloc, else a copy
        unsafe {
            let new = Layout::from_size_align_unchecked(new_size, layout.align());
            if served(layout).is_none() && served(new).is_none() {
                return System.realloc(ptr, layout, new_size);
            }
            let p = self.alloc(new);
            if !p.is_null() {
                std::ptr::copy_nonoverlapping(ptr, p, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
            p
        }
    }
}
