//! Backup and restore of a running server over gRPC (`locus backup`,
//! `locus restore`): object configs, models (their meshes as registered),
//! every event with its original time, in id order, and the declared
//! constraints. Learned stable poses and constraints are not copied: the
//! target learns them again from the replayed events.
//!
//! The file format is documented in `proto/locus/v1/backup.proto`: the line
//! `LOCUS-BACKUP 1`, then length-delimited `BackupRecord`s (header, configs,
//! models, events, declared constraints) and a trailer with the record counts
//! and the CRC-32 of everything before it. Both directions stream: the event
//! log is never held in memory. A restore reads the whole file once to check
//! it before it imports anything, so a truncated or damaged file imports
//! nothing.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

use prost::Message;

use crate::{ClientError, LocusClient, pb};
use pb::backup_record::Record;

/// The backup format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
const MAGIC_PREFIX: &str = "LOCUS-BACKUP ";
/// Events per ListEvents page while backing up.
const PAGE_SIZE: u32 = 1000;
/// Events queued towards the RecordEvents stream while restoring.
const STREAM_BUFFER: usize = 1024;
/// The largest record a reader accepts (a model's mesh is the largest), so a
/// damaged length cannot ask for gigabytes.
const MAX_RECORD_BYTES: u64 = 4 * crate::MAX_MESSAGE_BYTES as u64;

/// Why a backup or a restore failed.
#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a Locus backup: it does not start with \"LOCUS-BACKUP\"", path.display())]
    NotABackup { path: PathBuf },
    #[error(
        "{} is backup format {found:?}; this build reads format {FORMAT_VERSION}",
        path.display()
    )]
    Version { path: PathBuf, found: String },
    #[error("{} is damaged: {reason}; nothing was imported", path.display())]
    Damaged { path: PathBuf, reason: String },
    #[error(
        "the target server is not empty ({events} events, {models} models, {constraints} constraints, {configs} object configs); restore into a fresh server, or pass --force to add the backup to what is there"
    )]
    NotEmpty {
        events: String,
        models: usize,
        constraints: usize,
        configs: usize,
    },
    #[error("{what}: {source}")]
    Server { what: String, source: ClientError },
}

fn server(what: impl Into<String>) -> impl FnOnce(ClientError) -> BackupError {
    let what = what.into();
    move |source| BackupError::Server { what, source }
}

/// What a backup wrote.
#[derive(Clone, Debug, Default)]
pub struct BackupSummary {
    pub path: PathBuf,
    pub configs: u64,
    pub models: u64,
    /// Models left out, with the reason (registered before meshes were kept).
    pub skipped_models: Vec<(String, String)>,
    pub events: u64,
    pub declared_constraints: u64,
    pub bytes: u64,
    pub seconds: f64,
}

/// What a backup file holds, from its trailer (checked against the records).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BackupContents {
    pub header: pb::BackupHeader,
    pub configs: u64,
    pub models: u64,
    pub events: u64,
    pub declared_constraints: u64,
    pub bytes: u64,
}

/// What a restore imported.
#[derive(Clone, Debug, Default)]
pub struct RestoreSummary {
    pub configs: u64,
    pub models: u64,
    pub events: u64,
    pub declared_constraints: u64,
    pub seconds: f64,
}

/// Writes records, hashing every byte.
struct RecordWriter {
    path: PathBuf,
    file: BufWriter<File>,
    crc: crc32fast::Hasher,
    records: u64,
    bytes: u64,
}

impl RecordWriter {
    fn create(path: PathBuf) -> Result<Self, BackupError> {
        let file = File::create(&path).map_err(|source| BackupError::Io {
            path: path.clone(),
            source,
        })?;
        let mut w = Self {
            path,
            file: BufWriter::with_capacity(1 << 20, file),
            crc: crc32fast::Hasher::new(),
            records: 0,
            bytes: 0,
        };
        w.raw(format!("{MAGIC_PREFIX}{FORMAT_VERSION}\n").as_bytes())?;
        Ok(w)
    }

    fn raw(&mut self, bytes: &[u8]) -> Result<(), BackupError> {
        self.crc.update(bytes);
        self.bytes += bytes.len() as u64;
        self.file
            .write_all(bytes)
            .map_err(|source| BackupError::Io {
                path: self.path.clone(),
                source,
            })
    }

    fn record(&mut self, record: Record) -> Result<(), BackupError> {
        let bytes = pb::BackupRecord {
            record: Some(record),
        }
        .encode_length_delimited_to_vec();
        self.raw(&bytes)?;
        self.records += 1;
        Ok(())
    }

    /// Writes the trailer, flushes and fsyncs.
    fn finish(mut self, mut trailer: pb::BackupTrailer) -> Result<u64, BackupError> {
        trailer.records = self.records;
        trailer.crc32 = self.crc.clone().finalize();
        self.record(Record::Trailer(trailer))?;
        let path = self.path.clone();
        let io = |source| BackupError::Io {
            path: path.clone(),
            source,
        };
        let file = self.file.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        Ok(self.bytes)
    }
}

/// Reads records, checking the hash, the order and the trailer.
struct RecordReader {
    path: PathBuf,
    file: BufReader<File>,
    crc: crc32fast::Hasher,
    records: u64,
    bytes: u64,
}

impl RecordReader {
    fn open(path: &Path) -> Result<Self, BackupError> {
        let file = File::open(path).map_err(|source| BackupError::Io {
            path: path.to_owned(),
            source,
        })?;
        let mut r = Self {
            path: path.to_owned(),
            file: BufReader::with_capacity(1 << 20, file),
            crc: crc32fast::Hasher::new(),
            records: 0,
            bytes: 0,
        };
        let mut line = Vec::new();
        let mut byte = [0u8; 1];
        while line.len() < 64 {
            if r.read_some(&mut byte)? == 0 || byte[0] == b'\n' {
                break;
            }
            line.push(byte[0]);
        }
        let line = String::from_utf8_lossy(&line).into_owned();
        let Some(version) = line.strip_prefix(MAGIC_PREFIX) else {
            return Err(BackupError::NotABackup {
                path: path.to_owned(),
            });
        };
        if version != FORMAT_VERSION.to_string() || byte[0] != b'\n' {
            return Err(BackupError::Version {
                path: path.to_owned(),
                found: version.to_owned(),
            });
        }
        Ok(r)
    }

    fn damaged(&self, reason: impl Into<String>) -> BackupError {
        BackupError::Damaged {
            path: self.path.clone(),
            reason: reason.into(),
        }
    }

    /// Reads up to `buf.len()` bytes (fewer only at the end), hashing them.
    fn read_some(&mut self, buf: &mut [u8]) -> Result<usize, BackupError> {
        let mut n = 0;
        while n < buf.len() {
            match self.file.read(&mut buf[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(BackupError::Io {
                        path: self.path.clone(),
                        source,
                    });
                }
            }
        }
        self.crc.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    /// The next record and the CRC of every byte before it; `None` at a
    /// clean end of file.
    fn next(&mut self) -> Result<Option<(pb::BackupRecord, u32)>, BackupError> {
        let crc_before = self.crc.clone().finalize();
        let index = self.records;
        let mut len = 0u64;
        for shift in (0..).step_by(7).take(10) {
            let mut byte = [0u8; 1];
            if self.read_some(&mut byte)? == 0 {
                if shift == 0 {
                    return Ok(None);
                }
                return Err(self.damaged(format!("record #{index} is cut off in its length")));
            }
            len |= u64::from(byte[0] & 0x7f) << shift;
            if byte[0] & 0x80 == 0 {
                break;
            }
        }
        if len > MAX_RECORD_BYTES {
            return Err(self.damaged(format!(
                "record #{index} claims {len} bytes, more than any record can hold"
            )));
        }
        let mut body = vec![0u8; len as usize];
        if self.read_some(&mut body)? < body.len() {
            return Err(self.damaged(format!(
                "record #{index} is cut off: the file ends inside it (truncated?)"
            )));
        }
        let record = pb::BackupRecord::decode(body.as_slice())
            .map_err(|e| self.damaged(format!("record #{index} does not decode: {e}")))?;
        self.records += 1;
        Ok(Some((record, crc_before)))
    }
}

/// The section of a record: records must come in section order.
fn section(record: &Record) -> u8 {
    match record {
        Record::Header(_) => 0,
        Record::Config(_) => 1,
        Record::Model(_) => 2,
        Record::Event(_) => 3,
        Record::DeclaredConstraint(_) => 4,
        Record::Trailer(_) => 5,
    }
}

/// Reads the whole file and checks it: the first line, every record's
/// framing and section order, the trailer's counts and checksum, and that
/// nothing follows the trailer. Imports nothing.
pub fn verify(path: &Path) -> Result<BackupContents, BackupError> {
    let mut reader = RecordReader::open(path)?;
    let mut contents = BackupContents::default();
    let mut last_section = None;
    loop {
        let index = reader.records;
        let Some((record, crc_before)) = reader.next()? else {
            return Err(reader.damaged(format!(
                "it ends after {index} records without its trailer (truncated?)"
            )));
        };
        let Some(record) = record.record else {
            return Err(reader.damaged(format!("record #{index} is empty")));
        };
        let s = section(&record);
        if index == 0 && s != 0 {
            return Err(reader.damaged("the first record is not the header"));
        }
        if last_section.is_some_and(|last| s < last || (s == 0 && last == 0)) {
            return Err(reader.damaged(format!("record #{index} is out of order")));
        }
        last_section = Some(s);
        match record {
            Record::Header(h) => contents.header = h,
            Record::Config(_) => contents.configs += 1,
            Record::Model(_) => contents.models += 1,
            Record::Event(_) => contents.events += 1,
            Record::DeclaredConstraint(_) => contents.declared_constraints += 1,
            Record::Trailer(t) => {
                let counted = (
                    index,
                    contents.configs,
                    contents.models,
                    contents.events,
                    contents.declared_constraints,
                );
                let claimed = (
                    t.records,
                    t.configs,
                    t.models,
                    t.events,
                    t.declared_constraints,
                );
                if counted != claimed {
                    return Err(reader.damaged(format!(
                        "the trailer counts (records, configs, models, events, declared) {claimed:?} but the file holds {counted:?}"
                    )));
                }
                if t.crc32 != crc_before {
                    return Err(reader.damaged(format!(
                        "checksum mismatch: the trailer says {:08x}, the content hashes to {crc_before:08x}",
                        t.crc32
                    )));
                }
                let mut more = [0u8; 1];
                if reader.read_some(&mut more)? != 0 {
                    return Err(reader.damaged("bytes follow the trailer"));
                }
                contents.bytes = reader.bytes;
                return Ok(contents);
            }
        }
    }
}

fn partial_path(out: &Path) -> PathBuf {
    let mut name = out.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

/// Backs up the server behind `client` into `out`: written to
/// `out.partial`, fsynced, then renamed. The server keeps serving; events
/// recorded while the backup runs are in it up to the last page read.
pub async fn backup(
    client: &mut LocusClient,
    server_url: &str,
    out: &Path,
) -> Result<BackupSummary, BackupError> {
    let partial = partial_path(out);
    let result = write_backup(client, server_url, &partial).await;
    let mut summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_file(&partial);
            return Err(e);
        }
    };
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| BackupError::Io { path, source }
    };
    std::fs::rename(&partial, out).map_err(io(out))?;
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    File::open(&dir)
        .and_then(|d| d.sync_all())
        .map_err(io(&dir))?;
    summary.path = out.to_owned();
    Ok(summary)
}

async fn write_backup(
    client: &mut LocusClient,
    server_url: &str,
    path: &Path,
) -> Result<BackupSummary, BackupError> {
    let started = Instant::now();
    let mut summary = BackupSummary::default();
    let server_version = client.ping().await.map_err(server("Ping"))?;
    let mut w = RecordWriter::create(path.to_owned())?;
    w.record(Record::Header(pb::BackupHeader {
        format_version: FORMAT_VERSION,
        server_version,
        created_at: Some(crate::timestamp(SystemTime::now())),
        server_url: server_url.to_owned(),
    }))?;

    for config in client
        .list_object_configs()
        .await
        .map_err(server("ListObjectConfigs"))?
    {
        w.record(Record::Config(config))?;
        summary.configs += 1;
    }

    back_up_models(client, &mut w, &mut summary).await?;
    back_up_events(client, &mut w, &mut summary).await?;

    for c in client
        .list_constraints(None, pb::ConstraintKind::Unspecified, false)
        .await
        .map_err(server("ListConstraints"))?
    {
        if c.origin == pb::ConstraintOrigin::Declared as i32 {
            w.record(Record::DeclaredConstraint(c))?;
            summary.declared_constraints += 1;
        }
    }

    summary.bytes = w.finish(pb::BackupTrailer {
        records: 0,
        configs: summary.configs,
        models: summary.models,
        events: summary.events,
        declared_constraints: summary.declared_constraints,
        crc32: 0,
    })?;
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// Every model the server can export; one it cannot (FAILED_PRECONDITION)
/// is listed as skipped.
async fn back_up_models(
    client: &mut LocusClient,
    w: &mut RecordWriter,
    summary: &mut BackupSummary,
) -> Result<(), BackupError> {
    for model in client.list_models().await.map_err(server("ListModels"))? {
        match client.export_model(&model.object_type).await {
            Ok(m) => {
                w.record(Record::Model(m))?;
                summary.models += 1;
            }
            Err(ClientError::Status(s)) if s.code() == tonic::Code::FailedPrecondition => {
                summary
                    .skipped_models
                    .push((model.object_type, s.message().to_owned()));
            }
            Err(e) => return Err(server(format!("ExportModel {}", model.object_type))(e)),
        }
    }
    Ok(())
}

/// Every event, page by page.
async fn back_up_events(
    client: &mut LocusClient,
    w: &mut RecordWriter,
    summary: &mut BackupSummary,
) -> Result<(), BackupError> {
    let mut token = String::new();
    loop {
        let page = client
            .list_events(None, PAGE_SIZE, &token)
            .await
            .map_err(server("ListEvents"))?;
        for stored in page.events {
            let event = stored.event.ok_or_else(|| {
                server("ListEvents")(ClientError::InvalidResponse {
                    what: "StoredEvent without its event",
                })
            })?;
            w.record(Record::Event(event))?;
            summary.events += 1;
        }
        if page.next_page_token.is_empty() {
            return Ok(());
        }
        token = page.next_page_token;
    }
}

/// Checks that the target holds nothing a restore would mix with.
async fn check_empty(client: &mut LocusClient) -> Result<(), BackupError> {
    let events = client
        .list_events(None, 1, "")
        .await
        .map_err(server("ListEvents"))?;
    let models = client.list_models().await.map_err(server("ListModels"))?;
    let constraints = client
        .list_constraints(None, pb::ConstraintKind::Unspecified, true)
        .await
        .map_err(server("ListConstraints"))?;
    let configs = client
        .list_object_configs()
        .await
        .map_err(server("ListObjectConfigs"))?;
    if events.events.is_empty() && models.is_empty() && constraints.is_empty() && configs.is_empty()
    {
        return Ok(());
    }
    Err(BackupError::NotEmpty {
        events: match (events.events.len(), events.next_page_token.is_empty()) {
            (0, _) => "no".into(),
            (n, true) => n.to_string(),
            (_, false) => "some".into(),
        },
        models: models.len(),
        constraints: constraints.len(),
        configs: configs.len(),
    })
}

/// Restores `path` into the server behind `client`. The whole file is
/// checked first ([`verify`]); a target with any events, models,
/// constraints or configs is refused unless `force`. Order: configs (so
/// events are learned with the right ε), models (registered again, so the
/// running build prepares them), events (one RecordEvents stream, original
/// times), declared constraints (after the events, whose stable poses they
/// may name).
pub async fn restore(
    client: &mut LocusClient,
    path: &Path,
    force: bool,
) -> Result<RestoreSummary, BackupError> {
    let started = Instant::now();
    let owned = path.to_owned();
    let contents = tokio::task::spawn_blocking(move || verify(&owned))
        .await
        .map_err(|e| BackupError::Io {
            path: path.to_owned(),
            source: std::io::Error::other(e),
        })??;
    if !force {
        check_empty(client).await?;
    }
    let mut summary = RestoreSummary::default();
    let mut reader = RecordReader::open(path)?;
    let mut pending = restore_configs_and_models(client, &mut reader, &mut summary).await?;
    if matches!(pending, Some(Record::Event(_))) {
        pending = restore_events(client, &mut reader, pending, &mut summary).await?;
    }
    restore_declared_constraints(client, &mut reader, pending, &mut summary).await?;
    let restored = (
        summary.configs,
        summary.models,
        summary.events,
        summary.declared_constraints,
    );
    let expected = (
        contents.configs,
        contents.models,
        contents.events,
        contents.declared_constraints,
    );
    if restored != expected {
        return Err(reader.damaged(format!(
            "it changed while being restored: imported {restored:?}, checked {expected:?}"
        )));
    }
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// Configs and models, from the start of the file; returns the first
/// record of another kind.
async fn restore_configs_and_models(
    client: &mut LocusClient,
    reader: &mut RecordReader,
    summary: &mut RestoreSummary,
) -> Result<Option<Record>, BackupError> {
    while let Some((record, _)) = reader.next()? {
        match record.record {
            Some(Record::Header(_)) | None => {}
            Some(Record::Config(c)) => {
                client
                    .configure_object(&c.object_type, c.epsilon)
                    .await
                    .map_err(server(format!("ConfigureObject {}", c.object_type)))?;
                summary.configs += 1;
            }
            Some(Record::Model(m)) => {
                let format = pb::MeshFormat::try_from(m.format).unwrap_or_default();
                let units = pb::LengthUnit::try_from(m.units).unwrap_or_default();
                client
                    .register_model(&m.object_type, m.mesh, format, units)
                    .await
                    .map_err(server(format!("RegisterModel {}", m.object_type)))?;
                summary.models += 1;
            }
            Some(other) => return Ok(Some(other)),
        }
    }
    Ok(None)
}

/// Events, from `first` on, streamed into one RecordEvents call as they are
/// read; returns the first record of another kind.
async fn restore_events(
    client: &mut LocusClient,
    reader: &mut RecordReader,
    first: Option<Record>,
    summary: &mut RestoreSummary,
) -> Result<Option<Record>, BackupError> {
    let mut pending = None;
    let (tx, rx) = tokio::sync::mpsc::channel(STREAM_BUFFER);
    let mut stream_client = client.clone();
    let call = tokio::spawn(async move {
        stream_client
            .context()
            .record_events(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
    });
    let mut next = first;
    loop {
        match next.take() {
            Some(Record::Event(event)) => {
                let request = pb::RecordEventRequest { event: Some(event) };
                if tx.send(request).await.is_err() {
                    // The call ended early; its answer says why.
                    break;
                }
                summary.events += 1;
            }
            Some(other) => {
                pending = Some(other);
                break;
            }
            None => {}
        }
        match reader.next()? {
            Some((record, _)) => next = record.record,
            None => break,
        }
    }
    drop(tx);
    let response = call
        .await
        .map_err(|e| {
            server("RecordEvents")(ClientError::InvalidResponse {
                what: if e.is_panic() {
                    "stream task panicked"
                } else {
                    "stream task cancelled"
                },
            })
        })?
        .map_err(|s| server("RecordEvents")(ClientError::Status(s)))?
        .into_inner();
    if response.recorded != summary.events {
        return Err(server("RecordEvents")(ClientError::InvalidResponse {
            what: "count of recorded events",
        }));
    }
    Ok(pending)
}

/// Declared constraints, from `first` to the end of the file.
async fn restore_declared_constraints(
    client: &mut LocusClient,
    reader: &mut RecordReader,
    first: Option<Record>,
    summary: &mut RestoreSummary,
) -> Result<(), BackupError> {
    let mut next = first;
    loop {
        if let Some(Record::DeclaredConstraint(mut c)) = next.take() {
            let what = format!("DeclareConstraint {}", c.id);
            // A declared constraint that follows its type's ε shows that ε;
            // declare it without one so it keeps following.
            let type_epsilon = client
                .configure_object(&c.object_type, 0.0)
                .await
                .map_err(server(format!("ConfigureObject {}", c.object_type)))?;
            if c.epsilon == type_epsilon {
                c.epsilon = 0.0;
            }
            client.declare_constraint(c).await.map_err(server(what))?;
            summary.declared_constraints += 1;
        }
        match reader.next()? {
            Some((record, _)) => next = record.record,
            None => return Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_sample(path: &Path, events: u64) {
        let mut w = RecordWriter::create(path.to_owned()).unwrap();
        w.record(Record::Header(pb::BackupHeader {
            format_version: FORMAT_VERSION,
            ..Default::default()
        }))
        .unwrap();
        w.record(Record::Config(pb::ObjectConfig {
            object_type: "a".into(),
            epsilon: 0.05,
        }))
        .unwrap();
        for i in 0..events {
            w.record(Record::Event(pb::PoseEvent {
                object_type: "a".into(),
                source: format!("e{i}"),
                ..Default::default()
            }))
            .unwrap();
        }
        w.finish(pb::BackupTrailer {
            configs: 1,
            events,
            ..Default::default()
        })
        .unwrap();
    }

    fn reason(e: BackupError) -> String {
        match e {
            BackupError::Damaged { reason, .. } => reason,
            other => panic!("expected a damaged file, got {other}"),
        }
    }

    #[test]
    fn a_written_file_verifies_with_its_counts() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.bin");
        write_sample(&path, 100);
        let contents = verify(&path).unwrap();
        assert_eq!((contents.configs, contents.events), (1, 100));
        assert_eq!(contents.bytes, std::fs::metadata(&path).unwrap().len());
        let text = std::fs::read(&path).unwrap();
        assert!(text.starts_with(b"LOCUS-BACKUP 1\n"));
    }

    #[test]
    fn every_truncation_and_any_flipped_byte_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.bin");
        write_sample(&path, 20);
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.bin");
        for len in 15..bytes.len() {
            std::fs::write(&cut, &bytes[..len]).unwrap();
            let e = verify(&cut).expect_err("a truncated file must not verify");
            assert!(matches!(e, BackupError::Damaged { .. }), "{len}: {e}");
        }
        for i in (15..bytes.len()).step_by(7) {
            let mut flipped = bytes.clone();
            flipped[i] ^= 0x20;
            std::fs::write(&cut, &flipped).unwrap();
            assert!(verify(&cut).is_err(), "flipping byte {i} went unnoticed");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        std::fs::write(&cut, &longer).unwrap();
        assert_eq!(
            reason(verify(&cut).unwrap_err()),
            "bytes follow the trailer"
        );
    }

    #[test]
    fn other_files_and_versions_are_named_as_such() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x");
        std::fs::write(&path, b"hello\n").unwrap();
        assert!(matches!(
            verify(&path).unwrap_err(),
            BackupError::NotABackup { .. }
        ));
        std::fs::write(&path, b"LOCUS-BACKUP 9\n").unwrap();
        let e = verify(&path).unwrap_err();
        assert!(
            matches!(&e, BackupError::Version { found, .. } if found == "9"),
            "{e}"
        );
    }
}
