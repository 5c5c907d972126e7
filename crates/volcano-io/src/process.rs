//! The process's own memory, for the run log and the CLI's summary: what the memory estimate is checked
//! against.

/// Resident memory of this process, bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ProcessMemory {
    /// Resident now (`VmRSS`).
    pub rss_bytes: u64,
    /// The largest resident size so far (`VmHWM`, the peak RSS).
    pub peak_rss_bytes: u64,
}

/// This process's resident and peak resident memory from `/proc/self/status` (Linux); `None` where the
/// system has no such file.
pub fn process_memory() -> Option<ProcessMemory> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_status(&status)
}

/// `VmRSS` and `VmHWM` of a `/proc/<pid>/status` text (kB).
fn parse_status(status: &str) -> Option<ProcessMemory> {
    let kb = |key: &str| {
        status.lines().find_map(|l| l.strip_prefix(key)?.trim().strip_suffix("kB")?.trim().parse::<u64>().ok())
    };
    Some(ProcessMemory { rss_bytes: kb("VmRSS:")? * 1024, peak_rss_bytes: kb("VmHWM:")? * 1024 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_resident_and_peak_sizes() {
        let s = "Name:\tvolcano\nVmPeak:\t 3000000 kB\nVmHWM:\t 2873344 kB\nVmRSS:\t 1048576 kB\nThreads:\t3\n";
        assert_eq!(parse_status(s), Some(ProcessMemory { rss_bytes: 1024 * 1048576, peak_rss_bytes: 1024 * 2873344 }));
        assert_eq!(parse_status("VmRSS:\t12 kB\n"), None, "no peak");
        if cfg!(target_os = "linux") {
            let m = process_memory().expect("this process");
            assert!(m.rss_bytes > 0 && m.peak_rss_bytes >= m.rss_bytes, "{m:?}");
        }
    }
}
