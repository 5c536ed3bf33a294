//! bf16 weights multiplied where they lie in the checkpoint's memory mapping and, where asked,
//! copied into the process's own memory.
//!
//! A checkpoint stored in the dtype it is computed in needs no conversion, yet copying it out
//! of the mapping before serving makes the model wait: every page of the copy is fresh anonymous
//! memory the kernel must zero first (on a 2-vCPU Zen 4 VM, 7.5 GB of a 3B pack took 10–23 s,
//! two thirds of it in the kernel's page clearing), while the mapping's pages are the page
//! cache's own. So where our bf16 kernels take the products ([`super::products`]), the large
//! matrices (the linear layers and the token embedding) start in the mapping, as transformers'
//! `from_pretrained` leaves them, and the model is ready once the headers are read.
//!
//! How fast products on the mapping run depends on the page cache: the pack's pages are mapped
//! with 2 MiB pages where the cache holds them in large folios (ext4 on Linux 6.18 does when it
//! reads or writes a file in large pieces), and with 4 KiB pages otherwise. Interleaved
//! samples of a 3B pack, one server of each kind side by side: with 85–90 % of the mapping on
//! 2 MiB pages (`FilePmdMapped`), as the heap holds the copies (`cli::allocator`), 86–107 s
//! from the mapping against 97–106 s from a copy (five rounds, sums within 2 %); after memory
//! pressure had left 26 % of it on 2 MiB pages, 150 s against 112 s. So by default the service
//! looks before it decides ([`super::placement`]: kept in the mapping where it is on 2 MiB
//! pages, read again from the file or copied where it is not); `before-ready` always copies
//! at load, `background` copies on low-priority threads while serving, `never` keeps the
//! mapping, read in before ready ([`MappedWeights::make_resident`]). A product started on the
//! mapping finishes there, the next one reads the copy, and the mapping's pages are released.
//!
//! A [`MappedBf16`] keeps its file mapped (an `Arc` of the mapping), so the slices it hands out
//! live as long as the layer does. The mapping is read-only and shared with the page cache;
//! like every loader that maps safetensors, we rely on the file not being truncated or
//! rewritten while it is served (until its matrices are in memory): a pack is replaced by a
//! new directory or a rename, never by writing over its files.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock, Weak};

use anyhow::{bail, Result};
use candle_core::Tensor;
use half::bf16;
use memmap2::{Advice, Mmap, UncheckedAdvice};

/// A bf16 tensor stored little-endian at `start..` of a mapped file, and its copy in memory
/// once made.
pub struct MappedBf16 {
    map: Arc<Mmap>,
    /// Byte offset of the first element in the mapping (even: bf16 is 2-byte aligned).
    start: usize,
    dims: Vec<usize>,
    copy: OnceLock<Box<[bf16]>>,
}

impl std::fmt::Debug for MappedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MappedBf16")
            .field("start", &self.start)
            .field("dims", &self.dims)
            .finish()
    }
}

impl MappedBf16 {
    /// The tensor of `dims` at bytes `start..end` of `map`, or `None` where its values cannot
    /// be read in place: a big-endian host, an odd offset, or bytes that do not match `dims`.
    pub(super) fn new(map: Arc<Mmap>, start: usize, end: usize, dims: &[usize]) -> Option<Self> {
        let elems: usize = dims.iter().product();
        let aligned = (map.as_ptr() as usize + start).is_multiple_of(std::mem::align_of::<bf16>());
        let fits = end <= map.len() && end.checked_sub(start) == Some(elems * 2);
        (cfg!(target_endian = "little") && aligned && fits).then(|| Self {
            map,
            start,
            dims: dims.to_vec(),
            copy: OnceLock::new(),
        })
    }

    /// `(rows, columns)` of a matrix.
    pub fn dims2(&self) -> Result<(usize, usize)> {
        match self.dims[..] {
            [n, k] => Ok((n, k)),
            _ => bail!("a {:?} tensor is not a matrix", self.dims),
        }
    }

    /// The values, row-major: the copy in memory once there is one, else the mapping's.
    pub fn values(&self) -> &[bf16] {
        match self.copy.get() {
            Some(copy) => copy,
            None => self.mapped_values(),
        }
    }

    fn mapped_values(&self) -> &[bf16] {
        let elems = self.dims.iter().product();
        // SAFETY: `new` checked that `start..start + 2 * elems` lies in the mapping and is
        // 2-byte aligned; every bit pattern is a bf16 and the host is little-endian, as the file
        // is; the mapping is read-only and lives as long as `self` (the `Arc`).
        unsafe { std::slice::from_raw_parts(self.map.as_ptr().add(self.start).cast(), elems) }
    }

    /// Whether the values are read from the copy in memory.
    pub fn in_memory(&self) -> bool {
        self.copy.get().is_some()
    }

    /// Copies the values into memory (once), then releases the mapping's pages; the bytes
    /// copied (0 when already in memory). A product reading the mapping meanwhile is unaffected:
    /// a released page faults back in from the page cache with the same bytes.
    pub fn copy_into_memory(&self) -> usize {
        let mut copied = 0;
        self.copy.get_or_init(|| {
            let values: Box<[bf16]> = self.mapped_values().into();
            copied = values.len() * 2;
            values
        });
        if copied > 0 {
            self.release_pages();
        }
        copied
    }

    /// The tensor's bytes in the mapping.
    pub(super) fn mapped_bytes(&self) -> usize {
        self.mapped_values().len() * 2
    }

    /// Reads the tensor's pages of the mapping into the page cache (from the file, where it
    /// lacks them) and into the process's page tables, so that no product waits for them.
    pub(super) fn make_resident(&self) -> std::io::Result<()> {
        let len = self.mapped_bytes();
        #[cfg(target_os = "linux")]
        let populated = self.map.advise_range(Advice::PopulateRead, self.start, len);
        #[cfg(not(target_os = "linux"))]
        let populated: std::io::Result<()> = Err(std::io::ErrorKind::Unsupported.into());
        // Linux before 5.14 has no MADV_POPULATE_READ: start the file's read-ahead instead.
        populated.or_else(|_| self.map.advise_range(Advice::WillNeed, self.start, len))
    }

    /// Drops the tensor's resident pages of the mapping, for a copy that replaced it (MKL's
    /// packed layout); reading it again faults them back in from the page cache.
    pub fn release_pages(&self) {
        release_pages(&self.map, self.start, self.start + self.mapped_bytes());
    }

    /// Rows `ids` of a matrix, one after another (an embedding lookup); an id past the last row
    /// is an error that names it.
    pub fn rows(&self, ids: &[u32]) -> Result<Vec<bf16>> {
        let (n, k) = self.dims2()?;
        let values = self.values();
        let mut out = Vec::with_capacity(ids.len() * k);
        for &id in ids {
            let id = id as usize;
            if id >= n {
                bail!("token id {id} is outside the vocabulary of {n}");
            }
            out.extend_from_slice(&values[id * k..(id + 1) * k]);
        }
        Ok(out)
    }
}

/// Drops the whole pages of `map[start..end]` from the process's resident memory (the file's
/// page cache keeps them; a later read faults them back in). Best effort: a failure only costs
/// memory.
pub(super) fn release_pages(map: &Mmap, start: usize, end: usize) {
    let page = page_size();
    let base = map.as_ptr() as usize;
    // Only pages wholly inside the range: the neighbours' bytes on a shared page stay.
    let first = (base + start).div_ceil(page) * page - base;
    let last = ((base + end) / page) * page - base;
    if last > first {
        // SAFETY: the mapping is a read-only, shared file mapping (`Mmap::map`): MADV_DONTNEED
        // only drops the process's page-table entries of file pages, which fault back in from
        // the page cache with the same bytes, so a product still reading the range (from
        // another thread) is unaffected. This would not hold for a private or writable mapping,
        // whose written pages DONTNEED would discard.
        let _ =
            unsafe { map.unchecked_advise_range(UncheckedAdvice::DontNeed, first, last - first) };
    }
}

/// The kernel's page size.
fn page_size() -> usize {
    // SAFETY: sysconf has no preconditions.
    unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(4096) as usize
}

/// The share of the pages of `map[..len]` that are in the page cache (`mincore`), or `None`
/// where it cannot be told.
fn cached_share(map: &Mmap, len: usize) -> Option<f64> {
    #[cfg(target_os = "linux")]
    {
        let pages = len.div_ceil(page_size());
        let mut resident = vec![0u8; pages];
        // SAFETY: `map` is a live mapping of at least `len` bytes, page-aligned at its start,
        // and `resident` has one byte per page of the range.
        let err = unsafe { libc::mincore(map.as_ptr() as *mut _, len, resident.as_mut_ptr()) };
        (err == 0 && pages > 0)
            .then(|| resident.iter().filter(|&&r| r & 1 == 1).count() as f64 / pages as f64)
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (map, len);
        None
    }
}

/// Drops bytes `..len` of `map` (a mapping of all of `file`) from the process's page tables and,
/// where no other process maps them, from the page cache.
fn drop_from_page_cache(map: &Mmap, file: &std::fs::File, len: usize) -> std::io::Result<()> {
    // The whole file: its last, partial page too (the mapping covers it whole).
    let end = if len >= map.len() {
        map.len().next_multiple_of(page_size())
    } else {
        len - len % page_size()
    };
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // A fresh mapping of the same bytes in place of `map[..end]`, rather than its pages
        // released: MADV_DONTNEED leaves the page tables, and a 2 MiB folio read later into a
        // range that still has one is mapped with 4 KiB entries (not counted, and not fast, as
        // 2 MiB pages); the old mapping's tables go with it.
        // SAFETY: MAP_FIXED over this process's own read-only shared mapping of the same file
        // at the same offsets: the bytes a reader sees do not change, and the range stays
        // mapped (by `map`, which unmaps it when dropped).
        let fresh = unsafe {
            libc::mmap(
                map.as_ptr() as *mut libc::c_void,
                end,
                libc::PROT_READ,
                libc::MAP_SHARED | libc::MAP_FIXED,
                file.as_raw_fd(),
                0,
            )
        };
        if fresh == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: advice on the range just mapped; it changes no bytes.
        unsafe { libc::madvise(fresh, end, libc::MADV_HUGEPAGE) };
        // Pages still to be written back (a file just written) are not dropped: write them
        // first. Best effort: a failure leaves them cached, which the caller checks.
        // SAFETY: plain system calls on an open file; fadvise only drops clean cached pages,
        // which a later read brings back from the file with the same bytes.
        let _ = unsafe { libc::fdatasync(file.as_raw_fd()) };
        let err = unsafe {
            libc::posix_fadvise(
                file.as_raw_fd(),
                0,
                len as libc::off_t,
                libc::POSIX_FADV_DONTNEED,
            )
        };
        if err != 0 {
            return Err(std::io::Error::from_raw_os_error(err));
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (file, end);
        Err(std::io::ErrorKind::Unsupported.into())
    }
}

/// A matrix of the checkpoint: in the mapping ([`MappedBf16`]) where it can be used in place,
/// else loaded into a tensor of the model's dtype.
#[derive(Clone)]
pub enum Matrix {
    Loaded(Tensor),
    Mapped(Arc<MappedBf16>),
}

/// The model's matrices that were handed out in the mapping, to copy them into memory later
/// (those a layer dropped, packing its own copy for MKL, are skipped). It does not keep the
/// model alive: a clone can go to another thread.
#[derive(Default, Clone)]
pub struct MappedWeights {
    matrices: Vec<Weak<MappedBf16>>,
    /// The mapped files, to tell the page cache about them (`placement`).
    files: Vec<(Weak<Mmap>, Arc<std::fs::File>)>,
}

/// What [`MappedWeights::copy_into_memory`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Copied {
    pub matrices: usize,
    pub bytes: usize,
}

impl std::ops::Add for Copied {
    type Output = Self;
    fn add(self, other: Self) -> Self {
        Self {
            matrices: self.matrices + other.matrices,
            bytes: self.bytes + other.bytes,
        }
    }
}

impl MappedWeights {
    pub(super) fn push(&mut self, matrix: &Arc<MappedBf16>) {
        self.matrices.push(Arc::downgrade(matrix));
    }

    /// Names `file` as the one `map` maps.
    pub(super) fn push_file(&mut self, map: &Arc<Mmap>, file: std::fs::File) {
        self.files.push((Arc::downgrade(map), Arc::new(file)));
    }

    /// The matrices in use still read from the mapping.
    pub(super) fn still_mapped_matrices(&self) -> Vec<Arc<MappedBf16>> {
        self.matrices
            .iter()
            .filter_map(Weak::upgrade)
            .filter(|m| !m.in_memory())
            .collect()
    }

    /// The address ranges of the mapped files still in use, in the order of [`Self::live_files`].
    pub(super) fn file_ranges(&self) -> Vec<(usize, usize)> {
        self.live_files()
            .map(|(map, _)| (map.as_ptr() as usize, map.as_ptr() as usize + map.len()))
            .collect()
    }

    /// The mapped files still in use, with their mappings.
    fn live_files(&self) -> impl Iterator<Item = (Arc<Mmap>, &std::fs::File)> {
        self.files
            .iter()
            .filter_map(|(map, file)| Some((map.upgrade()?, &**file)))
    }

    /// Drops bytes `..len` of mapped file `index` (of [`Self::file_ranges`]) (all of it when shorter) from this process
    /// and from the page cache, then reads them again through the mapping: the time that took
    /// and the bytes read. `None`, before anything is dropped, where there is no file or the
    /// kernel cannot populate a mapping (before Linux 5.14); `None` after, where the page cache
    /// kept most of the range (pages another process maps, or a file system whose pages are
    /// its memory, such as tmpfs): then the read would time the cache, not the disk.
    pub(super) fn reread_start(
        &self,
        index: usize,
        len: usize,
    ) -> Option<(std::time::Duration, usize)> {
        let (map, file) = self.live_files().nth(index)?;
        let len = len.min(map.len());
        #[cfg(target_os = "linux")]
        map.advise_range(Advice::PopulateRead, 0, len.min(4096))
            .ok()?;
        drop_from_page_cache(&map, file, len).ok()?;
        if cached_share(&map, len)? > 0.1 {
            return None;
        }
        let started = std::time::Instant::now();
        #[cfg(target_os = "linux")]
        map.advise_range(Advice::PopulateRead, 0, len).ok()?;
        Some((started.elapsed(), len))
    }

    /// Drops every mapped file from this process and from the page cache, where no other process
    /// maps it, and reads it again through the mapping, into folios as large as the kernel
    /// makes them. Whole files, each read in one sweep from its start: a page left cached inside
    /// a 2 MiB block (a matrix's neighbour) keeps that block in small folios.
    pub(super) fn reread_files(&self) -> std::io::Result<()> {
        for (map, file) in self.live_files() {
            drop_from_page_cache(&map, file, map.len())?;
            #[cfg(target_os = "linux")]
            map.advise_range(Advice::PopulateRead, 0, map.len())?;
        }
        Ok(())
    }

    /// Matrices still read from the mapping, and their bytes.
    pub fn still_mapped(&self) -> Copied {
        let left = self.still_mapped_matrices();
        Copied {
            matrices: left.len(),
            bytes: left.iter().map(|m| m.mapped_bytes()).sum(),
        }
    }

    /// Matrices in use that were handed out in the mapping (in memory since, or not).
    pub fn len(&self) -> usize {
        self.matrices
            .iter()
            .filter(|m| m.strong_count() > 0)
            .count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reads every matrix still read from the mapping into memory where it lies (the page
    /// cache's pages, mapped into the process): what `--weights-in-memory never` does before
    /// the service is ready, so the first request does not read the pack from disk. A page
    /// cache already holding the pack takes a fraction of a second (7.5 GB: 0.17 s on a 2-vCPU
    /// VM); a cold one takes the disk's time, as a copy would. Best effort: a range the kernel
    /// refuses stays to be faulted in by the products and is counted out of the result (on a
    /// kernel without `MADV_POPULATE_READ`, one whose read-ahead was started counts in).
    ///
    /// On up to eight threads (nothing else runs at load): most of the time is the faults of
    /// the pages not mapped with 2 MiB ones, which the threads take in parallel.
    pub fn make_resident(&self) -> Copied {
        let next = AtomicUsize::new(0);
        // Eight at most (measured on two cores only): a step of the start, not of serving.
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(8));
        on_threads(threads, || {
            self.each_from(&next, &AtomicBool::new(false), |m| {
                let done = !m.in_memory() && m.make_resident().is_ok();
                if done {
                    m.mapped_bytes()
                } else {
                    0
                }
            })
        })
    }

    /// The address ranges of the mappings that hold matrices still read from them.
    pub(super) fn mapped_ranges(&self) -> Vec<(usize, usize)> {
        let mut ranges: Vec<(usize, usize)> = self
            .still_mapped_matrices()
            .iter()
            .map(|m| {
                let base = m.map.as_ptr() as usize;
                (base, base + m.map.len())
            })
            .collect();
        ranges.sort_unstable();
        ranges.dedup();
        ranges
    }

    /// Copies every matrix still in use into memory, one at a time, until `stop` is set or the
    /// model is gone.
    pub fn copy_into_memory(&self, stop: &AtomicBool) -> Copied {
        self.copy_from(&AtomicUsize::new(0), stop)
    }

    /// [`Self::copy_into_memory`] on this thread and up to `threads - 1` more, sharing the
    /// matrices between them.
    pub fn copy_on_threads(&self, threads: usize) -> Copied {
        let next = AtomicUsize::new(0);
        on_threads(threads, || self.copy_from(&next, &AtomicBool::new(false)))
    }

    /// Copies the matrices from the next one `next` names on, sharing `next` with other threads
    /// doing the same.
    fn copy_from(&self, next: &AtomicUsize, stop: &AtomicBool) -> Copied {
        self.each_from(next, stop, MappedBf16::copy_into_memory)
    }

    /// Runs `op` on each matrix still in use from the next one `next` names on (shared with
    /// other threads doing the same) until `stop` is set; counts those it did something to
    /// (`op` returns their bytes, 0 for nothing).
    fn each_from(
        &self,
        next: &AtomicUsize,
        stop: &AtomicBool,
        op: impl Fn(&MappedBf16) -> usize,
    ) -> Copied {
        let mut done = Copied::default();
        while !stop.load(Ordering::Relaxed) {
            let Some(m) = self.matrices.get(next.fetch_add(1, Ordering::Relaxed)) else {
                break;
            };
            if let Some(bytes) = m.upgrade().map(|m| op(&m)).filter(|&b| b > 0) {
                done = done + Copied { matrices: 1, bytes };
            }
        }
        done
    }

    /// [`Self::copy_into_memory`] on `threads` threads of its own at the lowest CPU priority (so
    /// the workers' products come first), logging what it did; ends early once the model is
    /// gone. Most of a copy's time is the kernel clearing the new pages, which threads share.
    pub fn copy_in_background(self, threads: usize) -> std::io::Result<()> {
        let this = Arc::new(self);
        let next = Arc::new(AtomicUsize::new(0));
        let left = this.still_mapped();
        let started = std::time::Instant::now();
        let (sender, done) = std::sync::mpsc::channel();
        for i in 0..threads.max(1) {
            let (this, next, sender) = (this.clone(), next.clone(), sender.clone());
            std::thread::Builder::new()
                .name(format!("lkalert-weights-{i}"))
                .spawn(move || {
                    lower_this_threads_priority();
                    let _ = sender.send(this.copy_from(&next, &AtomicBool::new(false)));
                })?;
        }
        drop(sender);
        std::thread::Builder::new()
            .name("lkalert-weights".into())
            .spawn(move || {
                let copied = done.iter().fold(Copied::default(), std::ops::Add::add);
                tracing::info!(
                    matrices = copied.matrices,
                    bytes = copied.bytes,
                    of_bytes = left.bytes,
                    ms = started.elapsed().as_millis() as u64,
                    "VLM weights copied from the checkpoint's mapping into memory"
                );
            })?;
        Ok(())
    }
}

/// Runs `work` on this thread and on up to `threads - 1` more, and adds up what they did. A
/// thread that cannot be started leaves its share to the others (`work` takes its items from a
/// shared counter).
fn on_threads(threads: usize, work: impl Fn() -> Copied + Sync) -> Copied {
    std::thread::scope(|scope| {
        let helpers: Vec<_> = (1..threads.max(1))
            .filter_map(|_| std::thread::Builder::new().spawn_scoped(scope, &work).ok())
            .collect();
        let mine = work();
        helpers
            .into_iter()
            .filter_map(|h| h.join().ok())
            .fold(mine, std::ops::Add::add)
    })
}

/// Nice 19 for the calling thread only (on Linux, priorities are per thread). Best effort.
fn lower_this_threads_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread's own id.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 19);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mapped_file(bytes: &[u8]) -> Arc<Mmap> {
        // One folder per call: the tests run in parallel in one process.
        static CALLS: AtomicUsize = AtomicUsize::new(0);
        let dir = std::env::temp_dir().join(format!(
            "lkalert-mapped-{}-{}",
            std::process::id(),
            CALLS.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("values.bin");
        std::fs::write(&path, bytes).unwrap();
        let file = std::fs::File::open(&path).unwrap();
        // SAFETY: a file of this test's own, not changed while mapped.
        let map = unsafe { Mmap::map(&file) }.unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        Arc::new(map)
    }

    #[test]
    fn reads_values_and_rows_in_place() {
        let values: Vec<bf16> = (0..12).map(|i| bf16::from_f32(i as f32 - 3.5)).collect();
        let mut bytes = vec![0u8; 4];
        bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        let map = mapped_file(&bytes);
        let m = MappedBf16::new(map.clone(), 4, 4 + 24, &[3, 4]).unwrap();
        assert_eq!(m.values(), values.as_slice());
        assert!(!m.in_memory());
        assert_eq!(m.dims2().unwrap(), (3, 4));
        assert_eq!(
            m.rows(&[2, 0]).unwrap(),
            [&values[8..12], &values[0..4]].concat()
        );
        let err = m.rows(&[3]).unwrap_err().to_string();
        assert!(err.contains("token id 3"), "{err}");
    }

    #[test]
    fn copies_into_memory_once_and_reads_the_copy_after() {
        let values: Vec<bf16> = (0..4096).map(|i| bf16::from_f32(i as f32)).collect();
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let map = mapped_file(&bytes);
        let a = Arc::new(MappedBf16::new(map.clone(), 0, 4096, &[32, 64]).unwrap());
        let b = Arc::new(MappedBf16::new(map.clone(), 4096, 8192, &[2048]).unwrap());
        let dropped = Arc::new(MappedBf16::new(map, 0, 8192, &[4096]).unwrap());
        let mut weights = MappedWeights::default();
        for m in [&a, &b, &dropped] {
            weights.push(m);
        }
        drop(dropped);
        assert_eq!(weights.len(), 2);
        assert_eq!(
            weights.still_mapped(),
            Copied {
                matrices: 2,
                bytes: 8192
            }
        );
        let mapped_ptr = a.values().as_ptr();
        let stop = AtomicBool::new(false);
        assert_eq!(
            weights.copy_into_memory(&stop),
            Copied {
                matrices: 2,
                bytes: 8192
            }
        );
        assert!(a.in_memory() && b.in_memory());
        assert_ne!(a.values().as_ptr(), mapped_ptr, "still reads the mapping");
        assert_eq!(a.values(), &values[..2048]);
        assert_eq!(b.values(), &values[2048..]);
        assert_eq!(weights.still_mapped(), Copied::default());
        // Nothing left to copy; a stopped copy copies nothing.
        assert_eq!(weights.copy_into_memory(&stop), Copied::default());
        let c = Arc::new(MappedBf16::new(mapped_file(&bytes[..64]), 0, 64, &[32]).unwrap());
        let mut more = MappedWeights::default();
        more.push(&c);
        stop.store(true, Ordering::Relaxed);
        assert_eq!(more.copy_into_memory(&stop), Copied::default());
        assert!(!c.in_memory());
    }

    /// Which of the pages of `values` are mapped into this process (`/proc/self/pagemap`'s
    /// "present" bit, readable without privileges).
    #[cfg(target_os = "linux")]
    fn present_pages(values: &[bf16]) -> Vec<bool> {
        use std::io::{Read, Seek, SeekFrom};
        let page = 4096;
        let first = values.as_ptr() as usize / page;
        let last = (values.as_ptr() as usize + values.len() * 2 - 1) / page;
        let mut pagemap = std::fs::File::open("/proc/self/pagemap").unwrap();
        pagemap.seek(SeekFrom::Start(first as u64 * 8)).unwrap();
        let mut entries = vec![0u8; (last - first + 1) * 8];
        pagemap.read_exact(&mut entries).unwrap();
        entries
            .chunks(8)
            .map(|e| u64::from_le_bytes(e.try_into().unwrap()) >> 63 == 1)
            .collect()
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn makes_the_mapped_pages_resident_before_any_product_reads_them() {
        let bytes: Vec<u8> = (0..64 * 1024).map(|i| (i % 253) as u8).collect();
        let map = mapped_file(&bytes);
        let a = Arc::new(MappedBf16::new(map.clone(), 0, 32 * 1024, &[16384]).unwrap());
        let b = Arc::new(MappedBf16::new(map, 32 * 1024, 64 * 1024, &[16384]).unwrap());
        let mut weights = MappedWeights::default();
        weights.push(&a);
        weights.push(&b);
        // Mapped but not touched: no page of the mapping is in the page tables yet.
        a.release_pages();
        b.release_pages();
        assert!(!present_pages(a.values()).contains(&true));
        b.copy_into_memory();
        // Only what is still read from the mapping is made resident.
        assert_eq!(
            weights.make_resident(),
            Copied {
                matrices: 1,
                bytes: 32 * 1024
            }
        );
        assert!(
            present_pages(a.values()).iter().all(|&p| p),
            "{:?}",
            present_pages(a.values())
        );
        let read: Vec<u8> = a.values().iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(read, bytes[..32 * 1024]);
    }

    #[test]
    fn copies_in_the_background_on_several_threads() {
        let bytes: Vec<u8> = (0..64 * 1024).map(|i| (i % 251) as u8).collect();
        let map = mapped_file(&bytes);
        let matrices: Vec<Arc<MappedBf16>> = (0..16)
            .map(|i| {
                Arc::new(MappedBf16::new(map.clone(), i * 4096, (i + 1) * 4096, &[2048]).unwrap())
            })
            .collect();
        let mut weights = MappedWeights::default();
        matrices.iter().for_each(|m| weights.push(m));
        let watch = weights.clone();
        weights.copy_in_background(3).unwrap();
        // Far above any machine's time for 64 KiB: the verdict is whether it happens at all.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        while watch.still_mapped().matrices > 0 {
            assert!(
                std::time::Instant::now() < deadline,
                "the copy never finished"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        for (i, m) in matrices.iter().enumerate() {
            let expected: Vec<u8> = m.values().iter().flat_map(|v| v.to_le_bytes()).collect();
            assert_eq!(expected, bytes[i * 4096..(i + 1) * 4096], "matrix {i}");
        }
    }

    #[test]
    fn refuses_what_it_cannot_read_in_place() {
        let map = mapped_file(&[0u8; 32]);
        assert!(
            MappedBf16::new(map.clone(), 1, 9, &[4]).is_none(),
            "odd offset"
        );
        assert!(
            MappedBf16::new(map.clone(), 0, 6, &[4]).is_none(),
            "wrong length"
        );
        assert!(
            MappedBf16::new(map.clone(), 24, 40, &[8]).is_none(),
            "past the end"
        );
        assert!(MappedBf16::new(map, 0, 8, &[2, 2]).is_some());
    }
}
