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

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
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

pub struct Wal {
    file: File,
    len: u64,
    buf: Vec<u8>,
    pub commits_since_checkpoint: u32,
}

impl Wal {
    /// Opens the log and returns its intact records; a torn tail is cut off.
    pub fn open(path: &Path) -> std::io::Result<(Self, Records)> {
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)?;
        let mut records = Vec::new();
        let mut at = 0usize;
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
            records.push((EventId(u64::from_le_bytes(id)), payload.to_vec()));
            at += HEADER + len;
        }
        if at < bytes.len() {
            tracing::warn!(
                dropped_bytes = bytes.len() - at,
                "write-ahead log had a torn tail (a crash mid-write); cut off"
            );
            file.set_len(at as u64)?;
            file.sync_all()?;
        }
        Ok((
            Self {
                file,
                len: at as u64,
                buf: Vec::new(),
                commits_since_checkpoint: 0,
            },
            records,
        ))
    }

    /// Appends records with one write and one `fdatasync`.
    pub fn append<'a>(
        &mut self,
        records: impl Iterator<Item = (EventId, &'a [u8])>,
    ) -> std::io::Result<()> {
        self.buf.clear();
        for (id, payload) in records {
            let id = id.0.to_le_bytes();
            let len = u32::try_from(payload.len()).map_err(std::io::Error::other)?;
            self.buf.extend_from_slice(&len.to_le_bytes());
            self.buf
                .extend_from_slice(&crc32(&[&id, payload]).to_le_bytes());
            self.buf.extend_from_slice(&id);
            self.buf.extend_from_slice(payload);
        }
        self.file.write_all(&self.buf)?;
        self.file.sync_data()?;
        self.len += self.buf.len() as u64;
        self.commits_since_checkpoint += 1;
        Ok(())
    }

    #[must_use]
    pub fn needs_checkpoint(&self) -> bool {
        self.commits_since_checkpoint >= CHECKPOINT_COMMITS || self.len >= CHECKPOINT_BYTES
    }

    /// Empties the log. Only after sled holds every record durably.
    pub fn reset(&mut self) -> std::io::Result<()> {
        self.file.set_len(0)?;
        self.file.sync_all()?;
        self.len = 0;
        self.commits_since_checkpoint = 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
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
        // Writing the same records gives the same bytes.
        wal.reset().unwrap();
        let a: &[u8] = b"first";
        let b: &[u8] = b"second";
        wal.append([(EventId(1), a), (EventId(2), b)].into_iter())
            .unwrap();
        drop(wal);
        assert_eq!(std::fs::read(&path).unwrap(), hex(OLD_LOG));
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
        wal.reset().unwrap();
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
