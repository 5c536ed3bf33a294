//! Tuning of the C allocator for tensor work.
//!
//! candle allocates a fresh buffer for every intermediate tensor, many of them megabytes (the
//! vision tower's activations, attention scores). glibc serves blocks above its mmap threshold
//! (128 KiB at start, adapting upwards only slowly, 32 MiB at most) with `mmap` and returns them
//! with `munmap`, so each such buffer is page-faulted and zeroed by the kernel anew: about a sixth
//! of the prompt's time on the 3B-shaped benchmark. [`tune_for_tensors`] turns `mmap` for
//! blocks off and keeps freed memory in the process, so those buffers are reused from the heap.
//! The price: memory freed after a large prompt stays with the process (up to the trim
//! threshold) instead of going back to the kernel.
//!
//! Decoding streams every weight from memory once per step, and on 4 KiB pages the CPU's
//! prefetchers stop at each page's end. [`TensorAllocator`], the binaries' global allocator,
//! asks for transparent huge pages (`madvise(MADV_HUGEPAGE)`, which the kernel's default
//! `madvise` mode honours) on blocks of 32 MiB and more, such as the large f32 weight matrices.
//! Loaded first, the weights come from memory the heap has just grown into, so the advice comes
//! before their pages are touched (on a reused chunk it changes nothing). Measured on the f32 LM
//! head (151936 × 2048, two threads): 12.6–13.6 GB/s on 4 KiB pages, 16.4–17.5 GB/s on huge
//! pages.

/// glibc's largest accepted mmap threshold on 64-bit targets (`HEAP_MAX_SIZE / 2`); with
/// `mmap` off it only stops glibc adapting the threshold.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: libc::c_int = 32 << 20;

/// Freed memory kept before glibc trims the heap's top.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: libc::c_int = 1 << 30;

/// Sets the thresholds once, at process start, before the model allocates. A no-op elsewhere.
pub fn tune_for_tensors() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before other threads
    // allocate and its failure (return 0) leaves the defaults in place.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        // No block is mapped by itself: even those above the largest threshold (a full
        // attention block's scores, hundreds of MB) are served, and reused, from the heap.
        // Measured, bf16 batch 1: vision 2.98–3.10 s → 2.29–2.59 s, peak RSS 5.07 → 6.12 GB.
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// Blocks at least this large are advised: large weight matrices, not the many smaller
/// activations (each advice is a system call, and splits the heap's mapping where it lands).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const ADVISED_MIN: usize = 32 << 20;

/// A transparent huge page on x86-64 and on aarch64 with 4 KiB base pages.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const HUGE_PAGE: usize = 2 << 20;

/// The system allocator, asking for transparent huge pages on large blocks (see the module
/// text). Installed by the binaries, which call [`tune_for_tensors`] too.
pub struct TensorAllocator;

// SAFETY: every call is forwarded to the system allocator unchanged; the advice only changes
// how the kernel backs pages of a block the caller now owns.
unsafe impl std::alloc::GlobalAlloc for TensorAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let block = std::alloc::System.alloc(layout);
        advise_huge_pages(block, layout.size());
        block
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        let block = std::alloc::System.alloc_zeroed(layout);
        advise_huge_pages(block, layout.size());
        block
    }

    unsafe fn dealloc(&self, block: *mut u8, layout: std::alloc::Layout) {
        std::alloc::System.dealloc(block, layout)
    }

    unsafe fn realloc(
        &self,
        block: *mut u8,
        layout: std::alloc::Layout,
        new_size: usize,
    ) -> *mut u8 {
        let block = std::alloc::System.realloc(block, layout, new_size);
        advise_huge_pages(block, new_size);
        block
    }
}

/// Asks for huge pages on the whole 2 MiB pages inside a large block. Advice only: a kernel
/// that declines (THP off) leaves the block as it is.
fn advise_huge_pages(block: *mut u8, size: usize) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        if block.is_null() || size < ADVISED_MIN {
            return;
        }
        let start = (block as usize).next_multiple_of(HUGE_PAGE);
        let end = (block as usize + size) / HUGE_PAGE * HUGE_PAGE;
        if end > start {
            // SAFETY: the range lies inside the block just allocated; MADV_HUGEPAGE changes
            // no contents.
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = (block, size);
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use std::alloc::{GlobalAlloc, Layout};

    use super::*;

    /// The `VmFlags` of the mapping that holds `addr`, from the kernel's own account.
    fn vm_flags_at(addr: usize) -> Option<String> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let mut inside = false;
        for line in smaps.lines() {
            let range = line.split_whitespace().next().unwrap_or("");
            if let Some((start, end)) = range.split_once('-') {
                if let (Ok(start), Ok(end)) = (
                    usize::from_str_radix(start, 16),
                    usize::from_str_radix(end, 16),
                ) {
                    inside = (start..end).contains(&addr);
                    continue;
                }
            }
            if inside {
                if let Some(flags) = line.strip_prefix("VmFlags:") {
                    return Some(flags.trim().to_string());
                }
            }
        }
        None
    }

    #[test]
    fn large_blocks_are_advised_huge_pages_and_small_ones_are_not() {
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage").exists() {
            eprintln!("skipped: this kernel has no transparent huge pages");
            return;
        }
        let large = Layout::from_size_align(ADVISED_MIN + 3 * HUGE_PAGE, 64).unwrap();
        let small = Layout::from_size_align(HUGE_PAGE, 64).unwrap();
        // SAFETY: non-zero layouts, freed below with the same layouts.
        let (a, b) = unsafe { (TensorAllocator.alloc(large), TensorAllocator.alloc(small)) };
        assert!(!a.is_null() && !b.is_null());
        let inner = (a as usize).next_multiple_of(HUGE_PAGE) + HUGE_PAGE;
        let flags = vm_flags_at(inner).expect("the block's mapping");
        let small_flags = vm_flags_at(b as usize).expect("the small block's mapping");
        // SAFETY: allocated above with these layouts.
        unsafe {
            TensorAllocator.dealloc(a, large);
            TensorAllocator.dealloc(b, small);
        }
        // `hg`: the kernel's mark for MADV_HUGEPAGE.
        assert!(flags.split(' ').any(|f| f == "hg"), "large block: {flags}");
        assert!(
            !small_flags.split(' ').any(|f| f == "hg"),
            "small block: {small_flags}"
        );
    }
}
