//! Gives the heap's free memory back to the kernel every few seconds
//! (glibc's `malloc_trim`): what keeps the server's RSS from ratcheting up
//! under Locate load.
//!
//! Every Locate, Segment and SuggestPlace holds its cloud (4.9 MB at
//! 640×480) and makes buffers of that order while decoding and searching.
//! glibc's mmap threshold is dynamic: each freed mapping raises it to that
//! block's size (up to 32 MiB), so after the first cloud every cloud-sized
//! buffer comes from an arena's heap, which keeps freed memory for reuse and
//! gives back only a free top; between long-lived allocations (the store,
//! the learner) the heaps grow to the peak and stay there.
//!
//! Two cures were measured with the soak's load (16 cells, 3 × 120 s):
//! - a fixed mmap threshold (`MALLOC_MMAP_THRESHOLD_=262144`): RSS under
//!   load median 166 → 111 MB, but every cloud-sized buffer is then mapped
//!   and faulted in anew, and a Locate's transport (`locate_rtt`) went from
//!   p50 26 to 77 ms: refused;
//! - `malloc_trim(0)` every [`DEFAULT_TRIM_EVERY`] from a thread of its
//!   own: the free pages of every arena go back, and the buffers between two
//!   trims are reused as before, so only the first calls after a trim fault
//!   their pages in again. RSS under load median 164 → 143 MB, max 214 →
//!   184, at the phases' ends 145 / 184 / 56 → 70 / 84 / 100 MB, the same
//!   throughput within noise. The rest is the working set: the queued
//!   clouds (`--locate-queue-bytes`) and the searches.

use std::time::Duration;

/// The default `--malloc-trim-every`.
pub const DEFAULT_TRIM_EVERY: Duration = Duration::from_secs(10);

/// Starts a thread that trims the heap every `every` for the life of the
/// process; none for a zero interval, or off glibc (nothing to call).
/// Returns whether it started.
pub fn spawn_trimmer(every: Duration) -> bool {
    if every.is_zero() || !TRIM_SUPPORTED {
        return false;
    }
    std::thread::Builder::new()
        .name("malloc-trim".into())
        .spawn(move || {
            loop {
                std::thread::sleep(every);
                trim();
            }
        })
        .is_ok()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_SUPPORTED: bool = true;
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
const TRIM_SUPPORTED: bool = false;

/// Returns the free pages of every arena to the kernel; whether any were.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(
    unsafe_code,
    reason = "malloc_trim is glibc's only way to give back the free pages inside its heaps"
)]
pub fn trim() -> bool {
    // SAFETY: malloc_trim takes an integer (the bytes to keep at the top of
    // the main heap) and only releases free memory; glibc locks each arena
    // while it walks it, so any thread may call it at any time.
    unsafe { libc::malloc_trim(0) == 1 }
}

/// Nothing to do off glibc.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn trim() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_zero_interval_starts_no_trimmer() {
        assert!(!spawn_trimmer(Duration::ZERO));
    }

    /// 16 MiB freed inside the heap: the trim has pages to give back.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn a_trim_after_freeing_heap_blocks_gives_pages_back() {
        // 64 KiB blocks (below the mmap threshold: from the heap), each
        // followed by a small one kept, so that the freed blocks cannot
        // merge into the heap's top, which `free` itself would give back.
        let (blocks, pins): (Vec<Vec<u8>>, Vec<Box<u64>>) = (0..256_u64)
            .map(|i| (vec![i as u8; 64 * 1024], Box::new(i)))
            .unzip();
        assert_eq!(blocks.iter().map(Vec::len).sum::<usize>(), 16 << 20);
        drop(blocks);
        assert!(trim(), "16 MiB freed in the heap and no page given back");
        assert_eq!(pins.iter().map(|p| **p).sum::<u64>(), 255 * 256 / 2);
    }
}
