//! A write-ahead log for the event batches: what makes an event durable.
//!
//! A group commit appends its events here and issues one `fdatasync`; the
//! batch is applied to sled without flushing it. Every [`CHECKPOINT_COMMITS`]
//! commits (and on shutdown) sled is flushed and fsynced and the log emptied.
//! On open, every intact record is applied to sled again (idempotent: the same
//! key gets the same bytes), so an event acknowledged before a crash is never
//! lost. This halves the I/O of a commit against flushing sled each time.
//!
//! Record: `len: u32 | crc32(id ‖ payload): u32 | id: u64 | payload` (LE).
//! A torn or corrupt tail — a crash mid-write — ends the log there; it was
//! never acknowledged.
//!
//! Emptying the log at a checkpoint or a forget does not truncate the
//! file (opening and closing the store do, see [`Wal::truncate`]): it
//! writes a checkpoint marker (a record with no payload, whose id says
//! "every event up to here is in sled") at offset 0, and the next records
//! overwrite the file from there. Writing over blocks the file already has
//! makes a commit's `fdatasync` a data flush only; appending to a file just
//! truncated made every one of them also commit the file's new size and
//! blocks to the ext4 journal (measured on this machine: p50 ~150 vs ~300 µs
//! per `fdatasync` of 6.4 kB). What lies beyond the last record written
//! since the marker is an earlier checkpoint's, with ids no greater than the
//! marker's: a log's ids strictly increase, so reading stops at the first
//! record whose id does not.

use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::Path;

use crate::events::EventId;

/// Commits between checkpoints (sled flush + log reset).
pub const CHECKPOINT_COMMITS: u32 = 256;
/// A log larger than this is checkpointed at the next commit.
pub const CHECKPOINT_BYTES: u64 = 32 * 1024 * 1024;
const HEADER: usize = 16;

/// CRC-32 (IEEE 802.3, reflected: polynomial 0xEDB88320), the checksum the
/// log has always used; `crc32fast` computes that same CRC.
fn crc32(parts: &[&[u8]]) -> u32 {
    let mut hasher = crc32fast::Hasher::new();
    for part in parts {
        hasher.update(part);
    }
    hasher.finalize()
}

/// The intact records of a log: (id, encoded event).
pub type Records = Vec<(EventId, Vec<u8>)>;

/// Appends one record's bytes to `buf`.
fn encode_record(buf: &mut Vec<u8>, id: EventId, payload: &[u8]) -> std::io::Result<()> {
    let id = id.0.to_le_bytes();
    let len = u32::try_from(payload.len()).map_err(std::io::Error::other)?;
    buf.extend_from_slice(&len.to_le_bytes());
    buf.extend_from_slice(&crc32(&[&id, payload]).to_le_bytes());
    buf.extend_from_slice(&id);
    buf.extend_from_slice(payload);
    Ok(())
}

/// What the log's bytes hold: its records, the offset just past the last
/// one (or past the marker), and whether what follows, if anything, is an
/// intact record of an earlier checkpoint rather than a torn write.
struct Scan {
    records: Records,
    end: usize,
    stale_after: bool,
}

fn scan(bytes: &[u8]) -> Scan {
    let mut records = Vec::new();
    let mut at = 0usize;
    let mut last: Option<u64> = None;
    let mut stale_after = false;
    while let Some(header) = bytes.get(at..at + HEADER) {
        let len = u32::from_le_bytes([header[0], header[1], header[2], header[3]]) as usize;
        let crc = u32::from_le_bytes([header[4], header[5], header[6], header[7]]);
        let id_bytes = &header[8..16];
        let Some(payload) = bytes.get(at + HEADER..at + HEADER + len) else {
            break;
        };
        if crc32(&[id_bytes, payload]) != crc {
            break;
        }
        let mut id = [0u8; 8];
        id.copy_from_slice(id_bytes);
        let id = u64::from_le_bytes(id);
        if last.is_some_and(|last| id <= last) {
            // An earlier checkpoint's record, left where the log since
            // has not reached.
            stale_after = true;
            break;
        }
        last = Some(id);
        // A record without payload is a checkpoint marker, not an event
        // (an encoded event is never empty).
        if len > 0 {
            records.push((EventId(id), payload.to_vec()));
        }
        at += HEADER + len;
    }
    Scan {
        records,
        end: at,
        stale_after,
    }
}

pub struct Wal {
    file: File,
    /// Where the next record goes: just past the last one written since the
    /// marker. The file may be longer (an earlier checkpoint's records).
    len: u64,
    buf: Vec<u8>,
    pub commits_since_checkpoint: u32,
}

impl Wal {
    /// Opens the log and returns its intact records. Whatever follows them
    /// (a torn tail, or an earlier checkpoint's records) is cut off, so that
    /// from here on every byte past the end was written by this handle.
    pub fn open(path: &Path) -> std::io::Result<(Self, Records)> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)?;
        let Scan {
            records,
            end,
            stale_after,
        } = scan(&bytes);
        if end < bytes.len() {
            if stale_after {
                tracing::debug!(
                    bytes = bytes.len() - end,
                    "write-ahead log: an earlier checkpoint's records after the last one; cut off"
                );
            } else {
                tracing::warn!(
                    dropped_bytes = bytes.len() - end,
                    "write-ahead log had a torn tail (a crash mid-write); cut off"
                );
            }
            file.set_len(end as u64)?;
            file.sync_all()?;
        }
        Ok((
            Self {
                file,
                len: end as u64,
                buf: Vec::new(),
                commits_since_checkpoint: 0,
            },
            records,
        ))
    }

    /// Appends records with one write and one `fdatasync`. Their ids must be
    /// greater than every id written since the last [`Wal::reset`]. On an
    /// error nothing is appended: the file is cut back to where it was.
    pub fn append<'a>(
        &mut self,
        records: impl Iterator<Item = (EventId, &'a [u8])>,
    ) -> std::io::Result<()> {
        self.buf.clear();
        for (id, payload) in records {
            encode_record(&mut self.buf, id, payload)?;
        }
        let written = self
            .file
            .write_all_at(&self.buf, self.len)
            .and_then(|()| self.file.sync_data());
        if let Err(e) = written {
            // Whatever of it reached the file must not be read back as
            // records: they were never acknowledged, and their ids will be
            // given again.
            if let Err(cut) = self
                .file
                .set_len(self.len)
                .and_then(|()| self.file.sync_all())
            {
                tracing::error!(error = %cut, "could not cut a failed write off the write-ahead log");
            }
            return Err(e);
        }
        self.len += self.buf.len() as u64;
        self.commits_since_checkpoint += 1;
        Ok(())
    }

    #[must_use]
    pub fn needs_checkpoint(&self) -> bool {
        self.commits_since_checkpoint >= CHECKPOINT_COMMITS || self.len >= CHECKPOINT_BYTES
    }

    /// Empties the log and the file (at open and shutdown): only after
    /// sled holds every record durably. A store closed so holds an empty
    /// log, which the builds before checkpoint markers read too.
    pub fn truncate(&mut self) -> std::io::Result<()> {
        self.file.set_len(0)?;
        self.file.sync_all()?;
        self.len = 0;
        self.commits_since_checkpoint = 0;
        Ok(())
    }

    /// Empties the log in place (checkpoints, forgets): only after sled
    /// holds durably every record, and every event up to `through`. Writes
    /// the checkpoint marker at offset 0 and `fdatasync`s it; the records
    /// that follow overwrite the file.
    pub fn reset(&mut self, through: EventId) -> std::io::Result<()> {
        self.buf.clear();
        encode_record(&mut self.buf, through, &[])?;
        self.file.write_all_at(&self.buf, 0)?;
        self.file.sync_data()?;
        self.len = HEADER as u64;
        self.commits_since_checkpoint = 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use super::*;

    #[test]
    fn crc_matches_the_standard_check_value() {
        assert_eq!(crc32(&[b"123456789"]), 0xCBF4_3926);
        assert_eq!(crc32(&[b"1234", b"56789"]), 0xCBF4_3926);
    }

    /// Two records (ids 1 and 2, payloads "first" and "second") as the
    /// log's earlier, table-driven CRC wrote them.
    const OLD_LOG: &str = "050000004d86b1860100000000000000666972737406000000a00d0837\
                           02000000000000007365636f6e64";

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    #[test]
    fn a_log_written_before_reads_the_same_and_is_written_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wal");
        std::fs::write(&path, hex(OLD_LOG)).unwrap();
        let (mut wal, records) = Wal::open(&path).unwrap();
        assert_eq!(
            records,
            vec![
                (EventId(1), b"first".to_vec()),
                (EventId(2), b"second".to_vec())
            ]
        );
        drop(wal);
        // A new log holding the same records holds the same bytes.
        std::fs::remove_file(&path).unwrap();
        let a: &[u8] = b"first";
        let b: &[u8] = b"second";
        (wal, _) = Wal::open(&path).unwrap();
        wal.append([(EventId(1), a), (EventId(2), b)].into_iter())
            .unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), hex(OLD_LOG));
        // After a checkpoint they follow its marker, in the same format.
        wal.reset(EventId(0)).unwrap();
        wal.append([(EventId(1), a), (EventId(2), b)].into_iter())
            .unwrap();
        drop(wal);
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[HEADER..], &hex(OLD_LOG)[..]);
        assert_eq!(&bytes[..4], &[0, 0, 0, 0], "a marker has no payload");
    }

    /// A checkpoint leaves the file's bytes in place: the records before
    /// it, beyond what has been written since, are not read back, and what
    /// is written after it is.
    #[test]
    fn a_checkpoint_hides_the_records_before_it_though_their_bytes_remain() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wal");
        let long = vec![7u8; 300];
        let (mut wal, _) = Wal::open(&path).unwrap();
        wal.append((1..=5).map(|i| (EventId(i), long.as_slice())))
            .unwrap();
        let before = std::fs::metadata(&path).unwrap().len();
        wal.reset(EventId(5)).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().len(),
            before,
            "not truncated"
        );
        let short: &[u8] = b"six";
        wal.append(std::iter::once((EventId(6), short))).unwrap();
        drop(wal);
        // Records 2..=5 are still in the file, intact, after record 6.
        let (mut wal, records) = Wal::open(&path).unwrap();
        assert_eq!(records, vec![(EventId(6), b"six".to_vec())]);
        // Opening cut them off: what follows the end is this handle's.
        assert_eq!(
            std::fs::metadata(&path).unwrap().len(),
            (2 * HEADER + short.len()) as u64
        );
        wal.reset(EventId(6)).unwrap();
        drop(wal);
        assert!(Wal::open(&path).unwrap().1.is_empty());
        // Truncating leaves nothing, not even a marker.
        let (mut wal, _) = Wal::open(&path).unwrap();
        wal.truncate().unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 0);
        drop(wal);
        // Checkpoint after checkpoint, in place: only the last one's records.
        let (mut wal, _) = Wal::open(&path).unwrap();
        for round in 0..20u64 {
            let first = 7 + round * 10;
            let n = 10 - round % 7;
            wal.append((first..first + n).map(|i| (EventId(i), long.as_slice())))
                .unwrap();
            wal.reset(EventId(first + 9)).unwrap();
        }
        wal.append(std::iter::once((EventId(500), short))).unwrap();
        drop(wal);
        assert_eq!(
            Wal::open(&path).unwrap().1,
            vec![(EventId(500), b"six".to_vec())]
        );
    }

    #[test]
    fn records_survive_reopen_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wal");
        {
            let (mut wal, records) = Wal::open(&path).unwrap();
            assert!(records.is_empty());
            let a: &[u8] = b"first";
            let b: &[u8] = b"second";
            wal.append([(EventId(1), a), (EventId(2), b)].into_iter())
                .unwrap();
        }
        // A crash mid-write leaves half a record.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[9, 0, 0, 0, 1, 2]).unwrap();
        drop(f);
        let (mut wal, records) = Wal::open(&path).unwrap();
        assert_eq!(
            records,
            vec![
                (EventId(1), b"first".to_vec()),
                (EventId(2), b"second".to_vec())
            ]
        );
        // Appending after the cut continues a valid log.
        let c: &[u8] = b"third";
        wal.append(std::iter::once((EventId(3), c))).unwrap();
        drop(wal);
        let (mut wal, records) = Wal::open(&path).unwrap();
        assert_eq!(records.len(), 3);
        wal.reset(EventId(3)).unwrap();
        drop(wal);
        assert!(Wal::open(&path).unwrap().1.is_empty());
    }

    #[test]
    fn a_flipped_byte_ends_the_log_there() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wal");
        {
            let (mut wal, _) = Wal::open(&path).unwrap();
            let a: &[u8] = b"aaaa";
            let b: &[u8] = b"bbbb";
            wal.append([(EventId(1), a), (EventId(2), b)].into_iter())
                .unwrap();
        }
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0xFF;
        std::fs::write(&path, &bytes).unwrap();
        let (_, records) = Wal::open(&path).unwrap();
        assert_eq!(records, vec![(EventId(1), b"aaaa".to_vec())]);
    }
}
