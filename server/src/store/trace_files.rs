//! The SQLite backend's trace files: the chunk bytes of each stored trace in one file of its own,
//! under a trace directory beside the database (`<database>.traces/` unless `--trace-dir` says
//! otherwise). The rows stay the index: `traces.file` names the file, each `trace_chunks` row
//! says where its bytes lie in it (`data_offset`, `data_length`; its `data` is NULL).
//!
//! Why files: a full paper-run trace is ~430 kB of zstd chunks. As BLOBs they were written twice
//! by the kernel (into the WAL, then by the checkpoint into the database), checksummed and paged
//! through SQLite's cache on the one writer connection that submissions and claims also need
//! (~4 ms of its CPU per run); a file is written once, by the worker, and fsynced once.
//!
//! Durability: a file is written and `fdatasync`ed (and any directory it created fsynced, with
//! its parent) before the transaction that names it commits (see `queue::finish_many`); "stored
//! done" still means durable. One flush per file: a new file's name is made durable by the
//! `fdatasync` of its contents on Linux's journalling filesystems (ext4, XFS: the create is in the
//! journal transaction that the flush commits), and on ext4 without a journal (this machine's
//! root: `ext4_fsync_nojournal` in `perf`) by that flush too, which writes the new entry's
//! directory itself (`ext4_sync_parent`); a second flush, of the directory, measured another
//! ~4 ms of waiting per run on this machine's disk. POSIX promises neither. The name carries the attempt's claim
//! token, so an attempt whose lease expired never overwrites the file of the attempt that
//! committed; the result of a claim that is no longer current removes its file, and so does the
//! reaper for the attempts whose leases it ends. A write that fails removes what it wrote.
//! Deleting runs unlinks their files after the commit. A crash between the file and the commit,
//! or between the commit and an unlink, leaves an orphan: [`TraceFiles::sweep`] removes those at
//! start-up, before any worker runs (but for the files of claims still held, which the reaper
//! removes once their leases have expired).
//!
//! Layout: `<dir>/<fan>/<run id>.<claim token>.trace`, `<fan>` two hex digits of a hash of the run
//! id (256 directories: 100 000 runs make ~400 files each). Not a prefix of the id: a run id is a
//! UUIDv7, whose leading digits are its creation time, so a prefix would put a minute's runs in one
//! directory. The file holds the chunks in the trace's order, back to back ([`layout`]).

use std::collections::HashSet;
use std::fs::{self, File, OpenOptions};
use std::io::{self, IoSlice, Write};
use std::path::{Path, PathBuf};

use crate::trace_codec::EncodedTrace;

/// What a trace file's name ends with.
const SUFFIX: &str = ".trace";

/// The trace directory beside a database file by default: `<database>.traces`.
pub fn default_trace_dir(database: &Path) -> PathBuf {
    let mut dir = database.as_os_str().to_owned();
    dir.push(".traces");
    PathBuf::from(dir)
}

/// Where each chunk of `trace` lies in its file: `(offset, length)` per chunk, in order.
pub fn layout(trace: &EncodedTrace) -> Vec<(u64, u64)> {
    let mut offset = 0u64;
    trace
        .chunks
        .iter()
        .map(|chunk| {
            let at = (offset, chunk.data.len() as u64);
            offset += chunk.data.len() as u64;
            at
        })
        .collect()
}

/// Bytes of a trace's file.
pub fn file_bytes(trace: &EncodedTrace) -> u64 {
    trace
        .chunks
        .iter()
        .map(|chunk| chunk.data.len() as u64)
        .sum()
}

/// The name (relative to the trace directory) of the file of `run_id`'s trace stored by the
/// attempt holding `claim_token`.
pub fn file_name(run_id: &str, claim_token: &str) -> String {
    format!("{:02x}/{run_id}.{claim_token}{SUFFIX}", fan(run_id))
}

/// The claim token in a trace file's name, if it is one of ours.
fn token_of(file: &str) -> Option<&str> {
    let (_, token) = file.strip_suffix(SUFFIX)?.split_once('.')?;
    Some(token)
}

/// FNV-1a over the run id, folded to a byte: which of 256 directories holds its files.
fn fan(run_id: &str) -> u8 {
    let hash = run_id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |hash, byte| {
        (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    hash.to_le_bytes()
        .iter()
        .fold(0, |folded, byte| folded ^ byte)
}

/// A store's trace directory.
#[derive(Debug, Clone)]
pub struct TraceFiles {
    root: PathBuf,
}

impl TraceFiles {
    pub fn new(root: PathBuf) -> TraceFiles {
        TraceFiles { root }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.root.join(file)
    }

    /// Whether `file` is already written, `bytes` long: in this process only a [`Self::write`]
    /// that succeeded leaves one (a failed one removes its file), and no other process writes
    /// under a claim token of this one.
    pub fn is_written(&self, file: &str, bytes: u64) -> bool {
        fs::metadata(self.path(file)).is_ok_and(|metadata| metadata.len() == bytes)
    }

    /// Writes `trace`'s chunks as `file` durably: the file `fdatasync`ed, and every directory
    /// it created fsynced with its parent. A failure leaves no file at `file`.
    pub fn write(&self, file: &str, trace: &EncodedTrace) -> io::Result<()> {
        let path = self.path(file);
        self.write_at(&path, trace).map_err(|error| {
            let _ = fs::remove_file(&path);
            io::Error::new(
                error.kind(),
                format!("writing the trace file {}: {error}", path.display()),
            )
        })
    }

    fn write_at(&self, path: &Path, trace: &EncodedTrace) -> io::Result<()> {
        let directory = path.parent().unwrap_or(&self.root);
        let created = self.create_dirs(directory)?;
        write_synced(path, trace)?;
        sync_dirs(created.iter().map(PathBuf::as_path))
    }

    /// Creates the directories up to `directory`; returns those it created and their parents,
    /// whose entries changed, for an fsync.
    fn create_dirs(&self, directory: &Path) -> io::Result<Vec<PathBuf>> {
        let mut missing = Vec::new();
        let mut at = Some(directory);
        while let Some(dir) = at.filter(|dir| !dir.as_os_str().is_empty() && !dir.is_dir()) {
            missing.push(dir.to_path_buf());
            at = dir.parent();
        }
        if missing.is_empty() {
            return Ok(Vec::new());
        }
        fs::create_dir_all(directory)?;
        let parent = |dir: &PathBuf| match dir.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => parent.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let mut changed: Vec<PathBuf> = missing.iter().map(parent).collect();
        changed.extend(missing);
        changed.dedup();
        Ok(changed)
    }

    /// Reads `length` bytes at `offset` of `file`.
    pub fn read(&self, file: &str, offset: u64, length: u64) -> io::Result<Vec<u8>> {
        read_at(&File::open(self.path(file))?, offset, length)
    }

    /// Removes files (after the commit that forgot them); one that is already gone is fine.
    pub fn remove(&self, files: &[String]) {
        for file in files {
            match fs::remove_file(self.path(file)) {
                Err(error) if error.kind() != io::ErrorKind::NotFound => {
                    tracing::warn!(%error, file, "removing a trace file failed; it is removed at the next start");
                }
                _ => {}
            }
        }
    }

    /// Removes every trace file that `named` does not hold and whose claim token
    /// `held` does not hold (an attempt still running may be writing it); returns how many.
    pub fn sweep(&self, named: &HashSet<String>, held: &HashSet<String>) -> io::Result<usize> {
        let mut removed = 0;
        let fans = match fs::read_dir(&self.root) {
            Ok(fans) => fans,
            Err(error) if error.kind() == io::ErrorKind::NotFound => return Ok(0),
            Err(error) => return Err(error),
        };
        for fan in fans {
            let fan = fan?;
            if !fan.file_type()?.is_dir() {
                continue;
            }
            for entry in fs::read_dir(fan.path())? {
                let entry = entry?;
                let name = format!(
                    "{}/{}",
                    fan.file_name().to_string_lossy(),
                    entry.file_name().to_string_lossy()
                );
                let Some(token) = token_of(&name) else {
                    continue;
                };
                if !named.contains(&name) && !held.contains(token) {
                    fs::remove_file(entry.path())?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }

    /// Bytes of every file under the trace directory (for tests and benchmarks).
    pub fn bytes(&self) -> u64 {
        directory_bytes(&self.root)
    }
}

/// Bytes of the files under `dir`, recursively (0 when there is none).
pub fn directory_bytes(dir: &Path) -> u64 {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|entry| match entry.file_type() {
            Ok(kind) if kind.is_dir() => directory_bytes(&entry.path()),
            _ => entry.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}

fn write_synced(path: &Path, trace: &EncodedTrace) -> io::Result<()> {
    let mut file = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(path)?;
    let mut slices: Vec<IoSlice> = trace
        .chunks
        .iter()
        .map(|chunk| IoSlice::new(&chunk.data))
        .collect();
    write_all_vectored(&mut file, &mut slices)?;
    file.sync_data()
}

/// Every byte of `slices`, in order, in as few `writev` calls as the kernel takes (std's
/// `write_all_vectored` is unstable). One call for a whole trace, not one `write` per chunk: each
/// `write` to an ext4 file also updates its inode's times and size, ~30 times per trace (the
/// runtime's CPU per full run ~0.1 ms lower in the throughput bench; README). std passes at most
/// `IOV_MAX` slices a call; the loop writes the rest.
fn write_all_vectored(file: &mut File, mut slices: &mut [IoSlice<'_>]) -> io::Result<()> {
    IoSlice::advance_slices(&mut slices, 0);
    while !slices.is_empty() {
        match file.write_vectored(slices) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(written) => IoSlice::advance_slices(&mut slices, written),
            Err(error) if error.kind() == io::ErrorKind::Interrupted => {}
            Err(error) => return Err(error),
        }
    }
    Ok(())
}

fn sync_dirs<'a>(dirs: impl Iterator<Item = &'a Path>) -> io::Result<()> {
    for dir in dirs {
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

#[cfg(unix)]
pub(crate) fn read_at(file: &File, offset: u64, length: u64) -> io::Result<Vec<u8>> {
    use std::os::unix::fs::FileExt;
    let mut data = vec![0; usize::try_from(length).map_err(io::Error::other)?];
    file.read_exact_at(&mut data, offset)?;
    Ok(data)
}

#[cfg(not(unix))]
pub(crate) fn read_at(file: &File, offset: u64, length: u64) -> io::Result<Vec<u8>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = file;
    file.seek(SeekFrom::Start(offset))?;
    let mut data = vec![0; usize::try_from(length).map_err(io::Error::other)?];
    file.read_exact(&mut data)?;
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace_codec::{DEFAULT_CHUNK_ROWS, encode_trace};

    fn trace() -> EncodedTrace {
        let columns = vec!["t".to_string(), "z".to_string()];
        let rows = 3 * DEFAULT_CHUNK_ROWS + 7;
        let t: Vec<f64> = (0..rows).map(|i| i as f64 * 1e-3).collect();
        let z: Vec<f64> = t.iter().map(|t| (7.0 * t).sin()).collect();
        encode_trace(&columns, &[t, z], DEFAULT_CHUNK_ROWS, &[])
    }

    #[test]
    fn a_written_file_holds_every_chunk_where_its_layout_says() {
        let dir = tempfile::tempdir().unwrap();
        let files = TraceFiles::new(dir.path().join("db.traces"));
        let trace = trace();
        let name = file_name("run_1", "claim_a");
        files.write(&name, &trace).unwrap();
        assert!(files.is_written(&name, file_bytes(&trace)));
        for (chunk, (offset, length)) in trace.chunks.iter().zip(layout(&trace)) {
            assert_eq!(files.read(&name, offset, length).unwrap(), chunk.data);
        }
        assert_eq!(files.bytes(), file_bytes(&trace));
    }

    #[test]
    fn a_trace_of_more_chunks_than_one_writev_takes_is_written_whole() {
        // IOV_MAX is 1024 on Linux: 1500 chunks take at least two calls.
        let columns = vec!["t".to_string()];
        let t: Vec<f64> = (0..1500 * 4).map(|i| f64::from(i) * 0.25).collect();
        let trace = encode_trace(&columns, &[t], 4, &[]);
        assert_eq!(trace.chunks.len(), 1500);
        let dir = tempfile::tempdir().unwrap();
        let files = TraceFiles::new(dir.path().join("db.traces"));
        let name = file_name("run_1", "claim_a");
        files.write(&name, &trace).unwrap();
        assert!(files.is_written(&name, file_bytes(&trace)));
        for (chunk, (offset, length)) in trace.chunks.iter().zip(layout(&trace)) {
            assert_eq!(files.read(&name, offset, length).unwrap(), chunk.data);
        }
    }

    #[test]
    fn attempts_of_one_run_get_files_of_their_own_in_one_directory() {
        let first = file_name("run_1", "claim_a");
        let second = file_name("run_1", "claim_b");
        assert_ne!(first, second);
        assert_eq!(
            first.split_once('/').unwrap().0,
            second.split_once('/').unwrap().0
        );
        assert_eq!(token_of(&first), Some("claim_a"));
        assert_eq!(token_of(&second), Some("claim_b"));
        assert_eq!(token_of("ab/notes.txt"), None);
        let fans: HashSet<u8> = (0..2000).map(|i| fan(&format!("run_{i:032x}"))).collect();
        assert!(fans.len() > 200, "{} directories of 256", fans.len());
    }

    #[test]
    fn a_write_that_cannot_create_its_directory_fails_and_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("db.traces");
        fs::write(&root, b"not a directory").unwrap();
        let files = TraceFiles::new(root.clone());
        let name = file_name("run_1", "claim_a");
        assert!(files.write(&name, &trace()).is_err());
        assert!(!files.is_written(&name, file_bytes(&trace())));
        fs::remove_file(&root).unwrap();
        files.write(&name, &trace()).unwrap();
        assert!(files.is_written(&name, file_bytes(&trace())));
    }

    #[test]
    fn the_sweep_removes_only_files_no_row_names_and_no_running_claim_holds() {
        let dir = tempfile::tempdir().unwrap();
        let files = TraceFiles::new(dir.path().join("db.traces"));
        let trace = trace();
        let kept = file_name("run_1", "claim_a");
        let orphan = file_name("run_1", "claim_b");
        let running = file_name("run_2", "claim_c");
        for name in [&kept, &orphan, &running] {
            files.write(name, &trace).unwrap();
        }
        // Half written when the process died.
        let stray = files.path(&file_name("run_3", "claim_d"));
        fs::create_dir_all(stray.parent().unwrap()).unwrap();
        fs::write(&stray, b"half").unwrap();
        let named = HashSet::from([kept.clone()]);
        let held = HashSet::from(["claim_c".to_string()]);
        assert_eq!(files.sweep(&named, &held).unwrap(), 2);
        assert!(files.path(&kept).exists());
        assert!(files.path(&running).exists());
        assert!(!files.path(&orphan).exists());
        assert!(!stray.exists());
        assert_eq!(files.sweep(&named, &held).unwrap(), 0);
    }
}
