//! Where `--weights-in-memory auto` (the default) leaves the VLM's bf16 weights: in the
//! checkpoint's memory mapping, or copied into the process's memory.
//!
//! Serving from the mapping makes the service ready in under a second (the pack's pages are
//! the page cache's own); a copy takes 10–97 s for a 3B pack on a 2-vCPU VM, most of it the
//! kernel clearing fresh pages. Products on the mapping run as fast as on a copy only where it
//! is mapped with 2 MiB pages ([`MappingPages`]): 85–88 % of a 3B pack so gave samples within
//! 2 % of the copy's over five interleaved rounds, 26 % so gave 1.34x the copy's time
//! (BENCHMARKS.md, "interleaved"). So the service reads the weights in, looks, and:
//! - keeps the mapping where at least [`KEEP_MAPPING_AT`] of it is on 2 MiB pages;
//! - else, where the page cache holds the pack in small folios (a file just written, or read
//!   back after memory pressure), drops the pack from the cache and reads it again through the
//!   mapping, into large folios — if reading the start of its file least on 2 MiB pages again
//!   is measured faster than copying the last matrices, and what was read came back on 2 MiB
//!   pages — and keeps
//!   the mapping if that worked;
//! - else copies every matrix into memory before the service is ready.

use std::time::Instant;

use super::mapped::{Copied, MappedWeights};
pub use super::mapping_pages::MappingPages;

/// The share of a checkpoint's mapping on 2 MiB pages from which the weights are served where
/// they lie (between the 26 % measured slow and the 85 % measured as fast as a copy).
pub const KEEP_MAPPING_AT: f64 = 0.8;

/// Bytes each probe reads or copies (whole matrices, at least this many): enough to time, and
/// nothing is lost (what the copy probe copied stays copied).
const PROBE_BYTES: usize = 256 << 20;

/// Where [`keep_or_copy`] left the weights, and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Placement {
    /// Served from the mapping: `pages` of it on 2 MiB pages, after the re-read where there
    /// was one.
    Mapped {
        pages: MappingPages,
        reread: Option<Probes>,
    },
    /// Copied into memory: too little of the mapping on 2 MiB pages (`pages`; `None`: cannot be
    /// read on this system), and reading the file again was slower (`probes`) or did not help.
    Copied {
        pages: Option<MappingPages>,
        probes: Option<Probes>,
        copied: Copied,
    },
}

/// What the probes measured, bytes per second, and the mapping's pages before the re-read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probes {
    pub read_bytes_per_s: f64,
    pub copy_bytes_per_s: f64,
    /// Of the bytes the read probe read that were not on 2 MiB pages before (as many as its
    /// file's share), the share that came back on them.
    pub back_on_huge_pages: f64,
    pub before: MappingPages,
}

impl Probes {
    /// Whether reading the whole pack again pays: faster than copying it, and the part read
    /// came back on 2 MiB pages (a file system or kernel without large folios for the file
    /// would only read it in small ones again).
    pub fn reread_pays(&self) -> bool {
        self.read_bytes_per_s > self.copy_bytes_per_s && self.back_on_huge_pages >= 0.5
    }
}

/// Whether `pages` are enough on 2 MiB pages to serve from the mapping.
fn keeps(pages: &MappingPages) -> bool {
    pages.huge_share() >= KEEP_MAPPING_AT
}

/// The mapping's pages, or `None` where `/proc/self/smaps` cannot be read.
pub fn pages(weights: &MappedWeights) -> Option<MappingPages> {
    MappingPages::of_ranges(&weights.mapped_ranges())
}

/// Reads the weights still in the mapping in and decides where they are served from (see the
/// module doc); runs before the service is ready, with nothing else reading them.
pub fn keep_or_copy(weights: &MappedWeights) -> Placement {
    weights.make_resident();
    let Some(pages) = pages(weights) else {
        return Placement::Copied {
            pages: None,
            probes: None,
            copied: copy_all(weights),
        };
    };
    if keeps(&pages) {
        return Placement::Mapped {
            pages,
            reread: None,
        };
    }
    let probes = reread_if_faster(weights, pages, PROBE_BYTES);
    match (probes, self::pages(weights)) {
        (Some(probes), Some(after)) if probes.reread_pays() && keeps(&after) => Placement::Mapped {
            pages: after,
            reread: Some(probes),
        },
        (probes, after) => Placement::Copied {
            pages: after.or(Some(pages)),
            probes,
            copied: copy_all(weights),
        },
    }
}

/// Times reading the start of a file again from the disk and copying the last
/// matrices into memory, then, where reading again pays ([`Probes::reread_pays`]), drops every
/// file from the page cache and reads it again through the mapping. `None` where
/// there was not enough to probe or the page cache kept what it was asked to drop (then
/// nothing more is dropped).
///
/// The copy probe's rate is the best a copy does: its first pages are the cheapest (a whole
/// 3B pack copied at 0.14–0.22 GB/s on a 2-vCPU VM, the probe's first 256 MiB at 0.34 GB/s),
/// so reading wins only where it is faster than that.
fn reread_if_faster(
    weights: &MappedWeights,
    before: MappingPages,
    probe_bytes: usize,
) -> Option<Probes> {
    // Each probe needs its own bytes; a pack too small to probe is small to copy.
    if weights.still_mapped().bytes < 2 * probe_bytes {
        return None;
    }
    // The read probe reads the start of the file least on 2 MiB pages, and looks at that file's
    // pages before and after.
    let ranges = weights.file_ranges();
    let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap_or_default();
    let files: Vec<MappingPages> = ranges
        .iter()
        .map(|&range| MappingPages::from_smaps(&smaps, &[range]))
        .collect();
    let (index, file_before) = files
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.huge_share().total_cmp(&b.1.huge_share()))?;
    let (read_time, read) = weights.reread_start(index, probe_bytes)?;
    let file_after = MappingPages::of_ranges(&[ranges[index]]).unwrap_or_default();
    let gained = file_after
        .on_huge_pages
        .saturating_sub(file_before.on_huge_pages);
    let small_before = read as f64 * (1.0 - file_before.huge_share());
    // Copy probe: the last matrices, away from the re-read start (they stay copied).
    let started = Instant::now();
    let mut copied = 0;
    for m in weights.still_mapped_matrices().iter().rev() {
        copied += m.copy_into_memory();
        if copied >= probe_bytes {
            break;
        }
    }
    let copy_time = started.elapsed();
    if copied < probe_bytes {
        return None;
    }
    let probes = Probes {
        read_bytes_per_s: read as f64 / read_time.as_secs_f64().max(1e-9),
        copy_bytes_per_s: copied as f64 / copy_time.as_secs_f64().max(1e-9),
        back_on_huge_pages: (gained as f64 / small_before.max(1.0)).min(1.0),
        before,
    };
    if probes.reread_pays() {
        // A file left in the cache is read where it lies; the check after says how. What could
        // not be read again is read in by the products (or copied, after the check).
        let _ = weights.reread_files();
    }
    Some(probes)
}

/// Copies every matrix still in the mapping into memory, on two threads: most of a copy's time
/// is the kernel clearing the new pages, and every copying thread takes the allocator's one
/// arena lock.
fn copy_all(weights: &MappedWeights) -> Copied {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(2));
    weights.copy_on_threads(threads)
}

impl Placement {
    /// Whether the weights are served from the mapping.
    pub fn mapped(&self) -> bool {
        matches!(self, Self::Mapped { .. })
    }

    /// One line for `/v1/model` and the log.
    pub fn describe(&self) -> String {
        let keep = KEEP_MAPPING_AT * 100.0;
        let share = |p: &MappingPages| p.huge_share() * 100.0;
        let rates = |p: &Probes| {
            format!(
                "reading the file {:.2} GB/s, copying {:.2} GB/s",
                p.read_bytes_per_s / 1e9,
                p.copy_bytes_per_s / 1e9
            )
        };
        match self {
            Self::Mapped {
                pages,
                reread: None,
            } => format!(
                "served from the checkpoint's memory mapping: {:.0} % of it on 2 MiB pages \
                 (kept at {keep:.0} % or more)",
                share(pages)
            ),
            Self::Mapped {
                pages,
                reread: Some(p),
            } => format!(
                "served from the checkpoint's memory mapping: {:.0} % of it on 2 MiB pages after \
                 reading it again from the file ({:.0} % before; {})",
                share(pages),
                share(&p.before),
                rates(p)
            ),
            Self::Copied {
                pages: Some(pages),
                probes,
                ..
            } => format!(
                "copied into memory at load: {:.0} % of the checkpoint's mapping on 2 MiB pages \
                 (kept at {keep:.0} % or more), where products run slower{}",
                share(pages),
                match probes {
                    Some(p) if p.reread_pays() => format!(
                        "; read again from the file ({}), {:.0} % before",
                        rates(p),
                        share(&p.before)
                    ),
                    Some(p) => format!(
                        "; not read again: {}, {:.0} % of a part read again on 2 MiB pages",
                        rates(p),
                        p.back_on_huge_pages * 100.0
                    ),
                    None => String::new(),
                }
            ),
            Self::Copied { pages: None, .. } => "copied into memory at load: how the \
                checkpoint's mapping is paged cannot be read on this system"
                .to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vlm::mapped::MappedBf16;
    use half::bf16;
    use memmap2::Mmap;
    use std::sync::Arc;

    /// `count` matrices of 4 KiB each in one file of this test's own, and the file's bytes.
    fn weights_in_a_file(count: usize) -> (MappedWeights, Vec<Arc<MappedBf16>>, Vec<u8>) {
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let path = std::env::temp_dir().join(format!(
            "lkalert-placement-{}-{}.bin",
            std::process::id(),
            CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ));
        let bytes: Vec<u8> = (0..count * 4096).map(|i| (i % 241) as u8).collect();
        std::fs::write(&path, &bytes).unwrap();
        let file = std::fs::File::open(&path).unwrap();
        // SAFETY: a file of this test's own, not changed while mapped.
        let map = Arc::new(unsafe { Mmap::map(&file) }.unwrap());
        std::fs::remove_file(&path).unwrap();
        let matrices: Vec<_> = (0..count)
            .map(|i| {
                Arc::new(MappedBf16::new(map.clone(), i * 4096, (i + 1) * 4096, &[32, 64]).unwrap())
            })
            .collect();
        let mut weights = MappedWeights::default();
        matrices.iter().for_each(|m| weights.push(m));
        weights.push_file(&map, file);
        (weights, matrices, bytes)
    }

    fn values_are(matrices: &[Arc<MappedBf16>], bytes: &[u8]) {
        for (i, m) in matrices.iter().enumerate() {
            let read: Vec<u8> = m
                .values()
                .iter()
                .flat_map(|v: &bf16| v.to_le_bytes())
                .collect();
            assert_eq!(read, bytes[i * 4096..(i + 1) * 4096], "matrix {i}");
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_mapping_not_on_2_mib_pages_is_copied_before_ready() {
        // 64 KiB cannot be mapped with 2 MiB pages, and is too little to probe a re-read.
        let (weights, matrices, bytes) = weights_in_a_file(16);
        let placement = keep_or_copy(&weights);
        let Placement::Copied {
            pages: Some(pages),
            probes: None,
            copied,
        } = placement
        else {
            panic!("{placement:?}");
        };
        assert_eq!(pages.on_huge_pages, 0);
        assert_eq!(
            copied,
            Copied {
                matrices: 16,
                bytes: 16 * 4096
            }
        );
        assert!(!placement.mapped());
        assert!(matrices.iter().all(|m| m.in_memory()));
        assert_eq!(weights.still_mapped(), Copied::default());
        values_are(&matrices, &bytes);
        assert!(
            placement
                .describe()
                .starts_with("copied into memory at load: 0 % of the"),
            "{}",
            placement.describe()
        );
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn reading_again_from_the_file_probes_both_ways_and_keeps_every_byte() {
        let (weights, matrices, bytes) = weights_in_a_file(8);
        let before = MappingPages::default();
        let copied = |ms: &[Arc<MappedBf16>]| ms.iter().map(|m| m.in_memory()).collect::<Vec<_>>();
        match reread_if_faster(&weights, before, 8192) {
            Some(probes) => {
                assert_eq!(probes.before, before);
                // 8 KiB cannot come back on 2 MiB pages: reading all again does not pay.
                assert_eq!(probes.back_on_huge_pages, 0.0);
                assert!(!probes.reread_pays());
                // The copy probe took the last two matrices (8 KiB) into memory.
                assert_eq!(
                    copied(&matrices),
                    [false, false, false, false, false, false, true, true]
                );
            }
            // Where the page cache keeps what it is asked to drop (tmpfs), nothing is probed
            // further, and nothing copied.
            None => assert!(copied(&matrices).iter().all(|&c| !c)),
        }
        values_are(&matrices, &bytes);
        // Too little left to probe: nothing is dropped or copied.
        let (weights, matrices, _) = weights_in_a_file(2);
        assert_eq!(reread_if_faster(&weights, before, 8192), None);
        assert!(matrices.iter().all(|m| !m.in_memory()));
    }

    #[test]
    fn keeps_the_mapping_only_on_2_mib_pages_and_reads_again_only_where_it_pays() {
        let pages = |huge: u64| MappingPages {
            resident: 100,
            on_huge_pages: huge,
        };
        assert!(!keeps(&pages(79)) && keeps(&pages(80)) && keeps(&pages(100)));
        assert!(!keeps(&MappingPages::default()));
        let probes = |read: f64, copy: f64, back: f64| Probes {
            read_bytes_per_s: read,
            copy_bytes_per_s: copy,
            back_on_huge_pages: back,
            before: pages(0),
        };
        assert!(probes(2.0, 1.0, 0.99).reread_pays());
        assert!(
            !probes(1.0, 2.0, 0.99).reread_pays(),
            "the disk slower than a copy"
        );
        assert!(
            !probes(2.0, 1.0, 0.2).reread_pays(),
            "read back in small folios"
        );
    }

    #[test]
    fn says_where_the_weights_are_and_why() {
        let pages = |share: u64| MappingPages {
            resident: 100,
            on_huge_pages: share,
        };
        let probes = |read: f64, copy: f64| Probes {
            read_bytes_per_s: read * 1e9,
            copy_bytes_per_s: copy * 1e9,
            back_on_huge_pages: 0.98,
            before: pages(2),
        };
        let mapped = Placement::Mapped {
            pages: pages(97),
            reread: None,
        };
        assert!(mapped.mapped());
        assert_eq!(
            mapped.describe(),
            "served from the checkpoint's memory mapping: 97 % of it on 2 MiB pages \
             (kept at 80 % or more)"
        );
        let reread = Placement::Mapped {
            pages: pages(99),
            reread: Some(probes(1.87, 1.65)),
        };
        assert_eq!(
            reread.describe(),
            "served from the checkpoint's memory mapping: 99 % of it on 2 MiB pages after \
             reading it again from the file (2 % before; reading the file 1.87 GB/s, copying \
             1.65 GB/s)"
        );
        let slower = Placement::Copied {
            pages: Some(pages(26)),
            probes: Some(probes(0.05, 1.6)),
            copied: Copied::default(),
        };
        assert!(slower.describe().ends_with(
            "where products run slower; not read again: reading the file 0.05 GB/s, \
             copying 1.60 GB/s, 98 % of a part read again on 2 MiB pages"
        ));
        let unknown = Placement::Copied {
            pages: None,
            probes: None,
            copied: Copied::default(),
        };
        assert!(unknown.describe().contains("cannot be read on this system"));
    }
}
