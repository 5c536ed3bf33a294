//! Tuning of the C allocator for tensor work.
//!
//! candle allocates a fresh buffer for every intermediate tensor, many of them megabytes (the
//! vision tower's activations, attention scores). glibc serves blocks above its mmap threshold
//! (128 KiB at start, adapting upwards only slowly) with `mmap` and returns them with `munmap`,
//! so each such buffer is page-faulted and zeroed by the kernel anew: about a sixth of the
//! prompt's time on the 3B-shaped benchmark. Raising the threshold to its maximum and keeping
//! freed memory in the process lets those buffers be reused from the heap.

/// glibc's largest accepted mmap threshold on 64-bit targets (`HEAP_MAX_SIZE / 2`).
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
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}
