//! The durable outbox of a drone: every report goes to disk before it is sent, and leaves
//! the disk only when the service confirms it is stored (its receipt, or `GET
//! /api/v1/reports/{id}`; a broker's PUBACK is not enough, DESIGN.md). With the service's
//! idempotency that makes delivery exactly-once end to end across crashes and lost links.
//!
//! One file per report in a directory, named by a sequence number so resends keep their
//! order: written to a temporary name, synced, renamed (atomic), and the directory synced,
//! so after a crash a report is either wholly there or not at all (a stray temporary file
//! is a report that was never accepted into the outbox: it is removed on open, and its
//! `push` had not returned). Bounded: when a push would pass the report or byte limit it is
//! refused with [`OutboxError::Full`] and nothing is written; nothing already in the outbox
//! is ever dropped to make room (the pipeline keeps the report, or stops adding, until
//! confirmations free space).

use std::collections::BTreeMap;
use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Limits of the outbox.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutboxLimits {
    /// Most reports held.
    pub max_reports: usize,
    /// Most bytes held.
    pub max_bytes: u64,
}

impl Default for OutboxLimits {
    fn default() -> Self {
        OutboxLimits {
            max_reports: 100_000,
            max_bytes: 1 << 30,
        }
    }
}

/// Why the outbox refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    /// The disk.
    #[error("outbox {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// A push would pass a limit; nothing was written.
    #[error("outbox full: {reports} reports, {bytes} bytes held (limits {max_reports}, {max_bytes}); confirm some first")]
    Full {
        /// Reports held.
        reports: usize,
        /// Bytes held.
        bytes: u64,
        /// The report limit.
        max_reports: usize,
        /// The byte limit.
        max_bytes: u64,
    },
    /// A stored file is not a report this outbox wrote.
    #[error("outbox {0}: not a report file (no report_id)")]
    Corrupt(PathBuf),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> OutboxError + '_ {
    move |source| OutboxError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A report waiting for confirmation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pending {
    /// Order of acceptance.
    pub seq: u64,
    /// The report's id.
    pub report_id: String,
    /// The report's JSON, as it will be sent.
    pub body: Vec<u8>,
}

/// The outbox.
#[derive(Debug)]
pub struct Outbox {
    dir: PathBuf,
    limits: OutboxLimits,
    /// seq → (report id, size).
    held: BTreeMap<u64, (String, u64)>,
    by_id: std::collections::HashMap<String, u64>,
    bytes: u64,
    next_seq: u64,
}

fn file_of(dir: &Path, seq: u64) -> PathBuf {
    dir.join(format!("{seq:016}.report"))
}

fn report_id_of(body: &[u8]) -> Option<String> {
    let v: serde_json::Value = serde_json::from_slice(body).ok()?;
    v.get("report_id")?.as_str().map(String::from)
}

fn sync_dir(dir: &Path) -> Result<(), OutboxError> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))
}

impl Outbox {
    /// Opens (creating) the outbox in `dir`, recovering what a previous run left.
    pub fn open(dir: impl Into<PathBuf>, limits: OutboxLimits) -> Result<Outbox, OutboxError> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let mut ob = Outbox {
            dir: dir.clone(),
            limits,
            held: BTreeMap::new(),
            by_id: Default::default(),
            bytes: 0,
            next_seq: 0,
        };
        for entry in fs::read_dir(&dir).map_err(io_err(&dir))? {
            let path = entry.map_err(io_err(&dir))?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if name.ends_with(".tmp") {
                // A push that crashed before its rename: never accepted.
                fs::remove_file(&path).map_err(io_err(&path))?;
                continue;
            }
            let Some(seq) = name
                .strip_suffix(".report")
                .and_then(|s| s.parse::<u64>().ok())
            else {
                continue;
            };
            let body = fs::read(&path).map_err(io_err(&path))?;
            let id = report_id_of(&body).ok_or_else(|| OutboxError::Corrupt(path.clone()))?;
            ob.bytes += body.len() as u64;
            ob.by_id.insert(id.clone(), seq);
            ob.held.insert(seq, (id, body.len() as u64));
            ob.next_seq = ob.next_seq.max(seq + 1);
        }
        sync_dir(&dir)?;
        Ok(ob)
    }

    /// Reports held.
    pub fn len(&self) -> usize {
        self.held.len()
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.held.is_empty()
    }

    /// Bytes held.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Accepts a report (its JSON, with a `report_id`): on disk before this returns. A report
    /// already held under the same id is not written again (its sequence is returned).
    pub fn push(&mut self, body: &[u8]) -> Result<u64, OutboxError> {
        let id = report_id_of(body).ok_or_else(|| OutboxError::Corrupt(self.dir.join("(push)")))?;
        if let Some(&seq) = self.by_id.get(&id) {
            return Ok(seq);
        }
        let size = body.len() as u64;
        if self.held.len() + 1 > self.limits.max_reports
            || self.bytes + size > self.limits.max_bytes
        {
            return Err(OutboxError::Full {
                reports: self.held.len(),
                bytes: self.bytes,
                max_reports: self.limits.max_reports,
                max_bytes: self.limits.max_bytes,
            });
        }
        let seq = self.next_seq;
        let path = file_of(&self.dir, seq);
        let tmp = path.with_extension("tmp");
        let written = (|| {
            let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
            f.write_all(body).map_err(io_err(&tmp))?;
            f.sync_all().map_err(io_err(&tmp))?;
            drop(f);
            fs::rename(&tmp, &path).map_err(io_err(&path))
        })();
        if let Err(e) = written {
            // A full disk fails the write part-way: the partial file would hold space the
            // next push needs (and is not a report). The caller still has the report.
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        sync_dir(&self.dir)?;
        self.next_seq += 1;
        self.bytes += size;
        self.by_id.insert(id.clone(), seq);
        self.held.insert(seq, (id, size));
        Ok(seq)
    }

    /// The reports waiting, oldest first (what to resend, in order).
    pub fn pending(&self) -> Result<Vec<Pending>, OutboxError> {
        self.held
            .iter()
            .map(|(&seq, (id, _))| {
                let path = file_of(&self.dir, seq);
                Ok(Pending {
                    seq,
                    report_id: id.clone(),
                    body: fs::read(&path).map_err(io_err(&path))?,
                })
            })
            .collect()
    }

    /// The service refused `report_id` for good: it moves to the outbox's `rejected/`
    /// folder with `reason` beside it (`.reason`), out of the resend queue. `false` when it
    /// was not held.
    pub fn reject(&mut self, report_id: &str, reason: &str) -> Result<bool, OutboxError> {
        let Some(&seq) = self.by_id.get(report_id) else {
            return Ok(false);
        };
        let dead = self.dir.join("rejected");
        fs::create_dir_all(&dead).map_err(io_err(&dead))?;
        let to = dead.join(format!("{seq:016}.report"));
        fs::write(to.with_extension("reason"), reason).map_err(io_err(&to))?;
        let from = file_of(&self.dir, seq);
        fs::rename(&from, &to).map_err(io_err(&from))?;
        sync_dir(&dead)?;
        sync_dir(&self.dir)?;
        self.by_id.remove(report_id);
        let (_, size) = self.held.remove(&seq).expect("indexed both ways");
        self.bytes -= size;
        Ok(true)
    }

    /// The service confirmed `report_id` is stored: it leaves the outbox. `false` when it
    /// was not held (a second receipt for the same report, say).
    pub fn confirm(&mut self, report_id: &str) -> Result<bool, OutboxError> {
        let Some(seq) = self.by_id.remove(report_id) else {
            return Ok(false);
        };
        let (_, size) = self.held.remove(&seq).expect("indexed both ways");
        let path = file_of(&self.dir, seq);
        fs::remove_file(&path).map_err(io_err(&path))?;
        sync_dir(&self.dir)?;
        self.bytes -= size;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: &str, n: usize) -> Vec<u8> {
        format!("{{\"report_id\":\"{id}\",\"pad\":\"{}\"}}", "x".repeat(n)).into_bytes()
    }

    fn pending_ids(ob: &Outbox) -> Vec<String> {
        ob.pending()
            .unwrap()
            .into_iter()
            .map(|p| p.report_id)
            .collect()
    }

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("pvfleet-outbox-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn reports_survive_a_restart_in_order_until_confirmed() {
        let dir = tmpdir("order");
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        for id in ["r-1", "r-2", "r-3"] {
            ob.push(&report(id, 10)).unwrap();
        }
        drop(ob); // a crash after the pushes returned
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        let ids = pending_ids(&ob);
        assert_eq!(ids, ["r-1", "r-2", "r-3"]);
        assert!(ob.confirm("r-2").unwrap());
        assert!(
            !ob.confirm("r-2").unwrap(),
            "a second receipt changes nothing"
        );
        drop(ob);
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        let ids = pending_ids(&ob);
        assert_eq!(ids, ["r-1", "r-3"]);
        // New reports come after the old ones, whatever was confirmed.
        ob.push(&report("r-4", 1)).unwrap();
        let last = ob.pending().unwrap().pop().unwrap();
        assert_eq!(last.report_id, "r-4");
        assert_eq!(last.body, report("r-4", 1));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_push_cut_off_by_a_crash_leaves_nothing_behind() {
        let dir = tmpdir("torn");
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        ob.push(&report("r-1", 5)).unwrap();
        // A crash between write and rename leaves a temporary file (maybe torn).
        fs::write(
            dir.join("0000000000000001.tmp"),
            b"{\"report_id\":\"r-2\",\"pa",
        )
        .unwrap();
        drop(ob);
        let ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        assert_eq!(ob.len(), 1);
        assert!(!dir.join("0000000000000001.tmp").exists());
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_full_outbox_refuses_new_reports_and_keeps_the_old() {
        let dir = tmpdir("full");
        let limits = OutboxLimits {
            max_reports: 2,
            max_bytes: 200,
        };
        let mut ob = Outbox::open(&dir, limits).unwrap();
        ob.push(&report("a", 10)).unwrap();
        ob.push(&report("b", 10)).unwrap();
        let e = ob.push(&report("c", 10)).unwrap_err();
        assert!(matches!(e, OutboxError::Full { reports: 2, .. }), "{e}");
        assert_eq!(ob.len(), 2);
        ob.confirm("a").unwrap();
        let e = ob.push(&report("big", 300)).unwrap_err();
        assert!(e.to_string().contains("outbox full"), "{e}");
        ob.push(&report("c", 10)).unwrap();
        assert_eq!(
            fs::read_dir(&dir).unwrap().count(),
            2,
            "nothing half written"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_rejected_report_leaves_the_queue_for_the_rejected_folder() {
        let dir = tmpdir("reject");
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        ob.push(&report("bad", 5)).unwrap();
        ob.push(&report("good", 5)).unwrap();
        assert!(ob.reject("bad", "HTTP 422: /detections/0/conf").unwrap());
        drop(ob);
        let ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        let ids = pending_ids(&ob);
        assert_eq!(ids, ["good"]);
        let reason = fs::read_to_string(dir.join("rejected/0000000000000000.reason")).unwrap();
        assert!(reason.contains("422"));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_same_report_is_held_once() {
        let dir = tmpdir("dup");
        let mut ob = Outbox::open(&dir, OutboxLimits::default()).unwrap();
        let a = ob.push(&report("r-1", 5)).unwrap();
        let b = ob.push(&report("r-1", 5)).unwrap();
        assert_eq!((a, b, ob.len()), (0, 0, 1));
        assert!(ob.push(b"{\"no_id\":1}").is_err());
        let _ = fs::remove_dir_all(&dir);
    }
}
