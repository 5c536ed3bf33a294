//! How much of a file mapping the kernel maps with 2 MiB pages, from `/proc/self/smaps`.
//!
//! Products on a checkpoint's mapping run as fast as on a copy in memory only where the page
//! cache holds the file in large folios, mapped with 2 MiB pages (`FilePmdMapped`); with 4 KiB
//! pages every TLB miss costs a page walk (two levels of them in a VM), and a 3B sample on a
//! 2-vCPU Zen 4 VM took 1.34x as long (BENCHMARKS.md, "interleaved"). What the cache holds
//! depends on how the file was read or written and on memory pressure since, so the service
//! looks before it decides ([`super::placement::keep_or_copy`]).

/// Resident bytes of some address ranges, and how many of them are mapped with 2 MiB pages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MappingPages {
    pub resident: u64,
    pub on_huge_pages: u64,
}

impl MappingPages {
    /// The share of the resident bytes on 2 MiB pages (0 when nothing is resident).
    pub fn huge_share(&self) -> f64 {
        if self.resident == 0 {
            0.0
        } else {
            self.on_huge_pages as f64 / self.resident as f64
        }
    }

    /// Reads this process's `/proc/self/smaps` for the mappings that overlap `ranges`
    /// (`start..end` addresses); `None` where there is no such file (not Linux) or it cannot be
    /// read.
    pub fn of_ranges(ranges: &[(usize, usize)]) -> Option<Self> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        Some(Self::from_smaps(&smaps, ranges))
    }

    /// Sums `Rss` and `FilePmdMapped` over the entries of `smaps` (its text) whose addresses
    /// overlap one of `ranges`.
    pub fn from_smaps(smaps: &str, ranges: &[(usize, usize)]) -> Self {
        let mut pages = Self::default();
        let mut counted = false;
        for line in smaps.lines() {
            if let Some((start, end)) = entry_header(line) {
                counted = ranges.iter().any(|&(s, e)| start < e && end > s);
                continue;
            }
            if !counted {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                continue;
            };
            let field = match key {
                "Rss" => &mut pages.resident,
                // A file's pages, or tmpfs's (a pack in memory-backed storage).
                "FilePmdMapped" | "ShmemPmdMapped" => &mut pages.on_huge_pages,
                _ => continue,
            };
            // "   4096 kB"
            if let Some(kb) = value
                .split_whitespace()
                .next()
                .and_then(|v| v.parse::<u64>().ok())
            {
                *field += kb * 1024;
            }
        }
        pages
    }
}

/// The address range of an entry's first line (`7f3c00000000-7f3c80000000 r--s 00000000 …`),
/// `None` for a field line (`Rss:   4 kB`).
fn entry_header(line: &str) -> Option<(usize, usize)> {
    let range = line.split_whitespace().next()?;
    let (start, end) = range.split_once('-')?;
    Some((
        usize::from_str_radix(start, 16).ok()?,
        usize::from_str_radix(end, 16).ok()?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMAPS: &str = "\
55d0c0000000-55d0c0100000 r-xp 00000000 fd:01 1234 /usr/bin/lkalert
Rss:                1024 kB
FilePmdMapped:         0 kB
7f0000000000-7f0080000000 r--s 00000000 fd:01 99 /packs/p/vlm/model-00001-of-00002.safetensors
Size:            2097152 kB
Rss:             2000000 kB
Pss:             2000000 kB
FilePmdMapped:   1800192 kB
AnonHugePages:         0 kB
VmFlags: rd sh mr mw me ms hg
7f0080000000-7f0080200000 rw-p 00000000 00:00 0
Rss:                2048 kB
AnonHugePages:      2048 kB
FilePmdMapped:         0 kB
7f1000000000-7f1040000000 r--s 00000000 fd:01 100 /packs/p/vlm/model-00002-of-00002.safetensors
Rss:              100000 kB
FilePmdMapped:         0 kB
";

    #[test]
    fn sums_only_the_entries_of_the_ranges_asked_for() {
        let first = (0x7f00_0000_0000, 0x7f00_8000_0000);
        let second = (0x7f10_0000_0000, 0x7f10_4000_0000);
        let one = MappingPages::from_smaps(SMAPS, &[first]);
        assert_eq!(
            one,
            MappingPages {
                resident: 2_000_000 * 1024,
                on_huge_pages: 1_800_192 * 1024
            }
        );
        assert!((one.huge_share() - 0.900096).abs() < 1e-6);
        let both = MappingPages::from_smaps(SMAPS, &[first, second]);
        assert_eq!(both.resident, 2_100_000 * 1024);
        assert_eq!(both.on_huge_pages, 1_800_192 * 1024);
        // A range inside an entry counts the whole entry; one that touches none, nothing.
        let inside = (0x7f10_0000_1000, 0x7f10_0000_2000);
        assert_eq!(
            MappingPages::from_smaps(SMAPS, &[inside]).resident,
            100_000 * 1024
        );
        assert_eq!(
            MappingPages::from_smaps(SMAPS, &[(0x1000, 0x2000)]),
            MappingPages::default()
        );
        assert_eq!(MappingPages::default().huge_share(), 0.0);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn reads_this_processs_own_mappings() {
        let data = vec![7u8; 256 * 1024];
        let start = data.as_ptr() as usize;
        let pages = MappingPages::of_ranges(&[(start, start + data.len())]).unwrap();
        // The heap pages holding `data` are resident (it was just written), and none of them
        // is a file's.
        assert!(pages.resident >= data.len() as u64, "{pages:?}");
        assert_eq!(pages.on_huge_pages, 0);
    }
}
