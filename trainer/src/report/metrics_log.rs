//! The training metrics log: one [`MetricsRecord`] per logged optimiser step, as JSON Lines
//! (`metrics.jsonl`, the source of truth) and as CSV beside it (`metrics.csv`, for
//! spreadsheets and plotting scripts).
//!
//! Each record is written as one line with one `write` call and no user-space buffer, so after a
//! `kill -9` the files hold every record appended before the kill and at most one torn last line.
//! A resumed run opens the log at the step of the checkpoint it resumes from: records past that
//! step (the run redoes those steps) and torn lines are dropped, both files are rewritten
//! atomically, and the log then grows exactly as it would have without the crash.
//!
//! Non-finite numbers (a diverged loss) are kept: JSON has no NaN, so they are written as the
//! strings `"NaN"`, `"inf"`, `"-inf"` (CSV: `NaN`, `inf`, `-inf`). A loss term the stage does
//! not compute is `null` in JSON and an empty CSV field.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{ReportError, Result, csv_field, write_file};

/// File name of the JSON Lines log inside the log folder.
pub const METRICS_JSONL: &str = "metrics.jsonl";
/// File name of the CSV log inside the log folder.
pub const METRICS_CSV: &str = "metrics.csv";
/// Longest line read back (a record is a few hundred bytes; longer lines mean a wrong file).
pub const MAX_LINE_BYTES: usize = 64 << 10;
/// Largest log file read back (about three million records).
pub const MAX_LOG_BYTES: u64 = 1 << 30;
/// The CSV header, also the column order of every row.
pub const CSV_HEADER: &str = "step,epoch,stage,lr,loss_total,loss_distance,loss_action,loss_states,loss_kl,\
samples_per_s,data_wait_fraction,wall_time_s";

pub use crate::train::state::Stage;

/// The metrics of one logged step. `step` is the global optimiser step, monotonic across stages
/// and epochs: resuming keeps the records with `step <=` the checkpoint's step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Global optimiser step (after this step's update).
    pub step: u64,
    /// Epoch within the stage.
    pub epoch: u64,
    /// Training stage.
    pub stage: Stage,
    /// Learning rate used for this step.
    #[serde(with = "num")]
    pub lr: f64,
    /// Total loss that was back-propagated.
    #[serde(with = "num")]
    pub loss_total: f64,
    /// Temporal-distance loss (policy stage); `None` where the stage has none.
    #[serde(with = "opt_num", default)]
    pub loss_distance: Option<f64>,
    /// Action loss: the bridge loss (policy) or the CVAE reconstruction loss.
    #[serde(with = "opt_num", default)]
    pub loss_action: Option<f64>,
    /// State terms (the rule-based prior's class + coordinate losses); `None` where absent.
    #[serde(with = "opt_num", default)]
    pub loss_states: Option<f64>,
    /// KL term (CVAE stage); `None` where absent.
    #[serde(with = "opt_num", default)]
    pub loss_kl: Option<f64>,
    /// Training throughput over the logging window, samples per second.
    #[serde(with = "num")]
    pub samples_per_s: f64,
    /// Share of the logging window spent waiting for data, 0..=1.
    #[serde(with = "num")]
    pub data_wait_fraction: f64,
    /// Wall-clock seconds since the run started (the caller carries it across resumes).
    #[serde(with = "num")]
    pub wall_time_s: f64,
}

impl MetricsRecord {
    /// The record as one JSON line (without the newline).
    pub fn to_json_line(&self) -> String {
        // Serialising plain numbers, strings and enums cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// The record as one CSV row in [`CSV_HEADER`] order (without the newline).
    pub fn to_csv_row(&self) -> String {
        let o = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
        [
            self.step.to_string(),
            self.epoch.to_string(),
            csv_field(self.stage.name()),
            self.lr.to_string(),
            self.loss_total.to_string(),
            o(self.loss_distance),
            o(self.loss_action),
            o(self.loss_states),
            o(self.loss_kl),
            self.samples_per_s.to_string(),
            self.data_wait_fraction.to_string(),
            self.wall_time_s.to_string(),
        ]
        .join(",")
    }
}

/// The append-only metrics log of one run (a folder holding [`METRICS_JSONL`] and [`METRICS_CSV`]).
#[derive(Debug)]
pub struct MetricsLog {
    dir: PathBuf,
    jsonl: File,
    csv: File,
    last_step: Option<u64>,
    len: usize,
}

impl MetricsLog {
    /// Opens (creating) the log in `dir` for appending.
    ///
    /// `resume_at_step`: the step of the checkpoint the run resumes from. Records with a larger
    /// step are dropped (the run redoes them). `None` keeps every complete record (a fresh run
    /// in an empty folder, or continuing without a crash). Either way a torn last line is
    /// dropped and the CSV is brought in line with the JSONL (rows it misses after a crash
    /// between the two writes are regenerated); when that changes a file, it is rewritten
    /// atomically (temp + fsync + rename + fsync of the folder) before anything is appended.
    /// A complete line that does not parse is an error, not silently deleted.
    pub fn open(dir: &Path, resume_at_step: Option<u64>) -> Result<MetricsLog> {
        std::fs::create_dir_all(dir).map_err(|source| ReportError::Io { op: "create", path: dir.into(), source })?;
        let jsonl_path = dir.join(METRICS_JSONL);
        let csv_path = dir.join(METRICS_CSV);

        let json_lines = read_lines(&jsonl_path)?;
        let mut kept: Vec<(usize, &str, MetricsRecord)> = Vec::new();
        for (i, line) in json_lines.complete.iter().enumerate() {
            let record = parse_record(&jsonl_path, i as u64 + 1, line)?;
            if resume_at_step.is_none_or(|s| record.step <= s) {
                kept.push((i, line, record));
            }
        }

        // CSV row j was written right after JSONL line j: reuse it while the steps agree
        // (byte-identical to what an uninterrupted run wrote), regenerate otherwise.
        let csv_lines = read_lines(&csv_path)?;
        let header_ok = csv_lines.complete.first().is_some_and(|h| h == CSV_HEADER);
        let rows: &[String] = if header_ok { &csv_lines.complete[1..] } else { &[] };
        let mut csv_text = String::with_capacity(CSV_HEADER.len() + 1 + kept.len() * 160);
        csv_text.push_str(CSV_HEADER);
        csv_text.push('\n');
        let mut json_text = String::with_capacity(kept.len() * 300);
        for (j, line, record) in &kept {
            json_text.push_str(line);
            json_text.push('\n');
            let step = record.step.to_string();
            match rows.get(*j) {
                Some(row) if row.split(',').next() == Some(step.as_str()) => csv_text.push_str(row),
                _ => csv_text.push_str(&record.to_csv_row()),
            }
            csv_text.push('\n');
        }

        if json_lines.bytes != json_text.as_bytes() {
            write_file(&jsonl_path, json_text.as_bytes())?;
        }
        if csv_lines.bytes != csv_text.as_bytes() {
            write_file(&csv_path, csv_text.as_bytes())?;
        }

        let append = |path: &Path| {
            OpenOptions::new().append(true).create(true).open(path).map_err(|source| ReportError::Io {
                op: "open",
                path: path.into(),
                source,
            })
        };
        Ok(MetricsLog {
            dir: dir.to_path_buf(),
            jsonl: append(&jsonl_path)?,
            csv: append(&csv_path)?,
            last_step: kept.iter().map(|(_, _, r)| r.step).max(),
            len: kept.len(),
        })
    }

    /// Appends one record to both files, one `write` per line, handed to the OS before returning
    /// (it survives the process being killed; [`flush_durable`](Self::flush_durable) makes it
    /// survive power loss). Steps may repeat but never go backwards.
    pub fn append(&mut self, record: &MetricsRecord) -> Result<()> {
        if let Some(last) = self.last_step.filter(|&l| record.step < l) {
            return Err(ReportError::StepOrder { step: record.step, last });
        }
        let mut json = record.to_json_line();
        json.push('\n');
        let mut row = record.to_csv_row();
        row.push('\n');
        let (jp, cp) = (self.jsonl_path(), self.csv_path());
        self.jsonl.write_all(json.as_bytes()).map_err(|source| ReportError::Io {
            op: "append to",
            path: jp,
            source,
        })?;
        self.csv.write_all(row.as_bytes()).map_err(|source| ReportError::Io { op: "append to", path: cp, source })?;
        self.last_step = Some(record.step);
        self.len += 1;
        Ok(())
    }

    /// Forces both files to the device (fsync). Call when a checkpoint is saved, so the log
    /// holds at least every record up to the checkpoint's step after a power loss.
    pub fn flush_durable(&mut self) -> Result<()> {
        let (jp, cp) = (self.jsonl_path(), self.csv_path());
        self.jsonl.sync_data().map_err(|source| ReportError::Io { op: "fsync", path: jp, source })?;
        self.csv.sync_data().map_err(|source| ReportError::Io { op: "fsync", path: cp, source })
    }

    /// Every record in the log, read back from the JSONL file.
    pub fn records(&self) -> Result<Vec<MetricsRecord>> {
        read_records(&self.jsonl_path())
    }

    /// Number of records in the log.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the log holds no record.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The step of the last record, if any.
    pub fn last_step(&self) -> Option<u64> {
        self.last_step
    }

    /// The log folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Path of the JSONL file.
    pub fn jsonl_path(&self) -> PathBuf {
        self.dir.join(METRICS_JSONL)
    }

    /// Path of the CSV file.
    pub fn csv_path(&self) -> PathBuf {
        self.dir.join(METRICS_CSV)
    }
}

/// Reads the records of a metrics JSONL file (of a finished run, or one still being written: an
/// incomplete last line is skipped). A missing file reads as no records. Lines longer than
/// [`MAX_LINE_BYTES`], files larger than [`MAX_LOG_BYTES`] and complete lines that do not parse
/// are errors.
pub fn read_records(path: &Path) -> Result<Vec<MetricsRecord>> {
    let lines = read_lines(path)?;
    lines.complete.iter().enumerate().map(|(i, l)| parse_record(path, i as u64 + 1, l)).collect()
}

fn parse_record(path: &Path, line: u64, text: &str) -> Result<MetricsRecord> {
    serde_json::from_str(text).map_err(|e| ReportError::BadLine { path: path.into(), line, reason: e.to_string() })
}

/// A log file split into lines.
struct Lines {
    /// The whole file as read.
    bytes: Vec<u8>,
    /// Newline-terminated lines, without the newline (a torn last line is left out).
    complete: Vec<String>,
}

/// Reads `path` (missing: empty) with the size and line-length limits.
fn read_lines(path: &Path) -> Result<Lines> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(Lines { bytes: Vec::new(), complete: Vec::new() });
        }
        Err(source) => return Err(ReportError::Io { op: "open", path: path.into(), source }),
    };
    let io = |source| ReportError::Io { op: "read", path: path.into(), source };
    let mut reader = BufReader::new(file.take(MAX_LOG_BYTES + 1));
    let mut bytes = Vec::new();
    let mut complete = Vec::new();
    loop {
        let start = bytes.len();
        // Read one line, at most MAX_LINE_BYTES + 1 bytes of it.
        let n = (&mut reader).take(MAX_LINE_BYTES as u64 + 1).read_until(b'\n', &mut bytes).map_err(io)?;
        if bytes.len() as u64 > MAX_LOG_BYTES {
            return Err(ReportError::FileTooLarge { path: path.into(), limit: MAX_LOG_BYTES });
        }
        if n == 0 {
            break;
        }
        let line = &bytes[start..];
        let line_no = complete.len() as u64 + 1;
        if line.last() != Some(&b'\n') {
            if n > MAX_LINE_BYTES {
                return Err(ReportError::LineTooLong { path: path.into(), line: line_no, limit: MAX_LINE_BYTES });
            }
            // Short of the limit and without its newline: the torn last line of the file.
            break;
        }
        let text = std::str::from_utf8(&line[..line.len() - 1]).map_err(|e| ReportError::BadLine {
            path: path.into(),
            line: line_no,
            reason: e.to_string(),
        })?;
        complete.push(text.to_owned());
    }
    Ok(Lines { bytes, complete })
}

/// Serde for an `f64` that may be non-finite: finite values as JSON numbers, NaN and infinities
/// as the strings `"NaN"`, `"inf"`, `"-inf"`.
mod num {
    use serde::{Deserialize, Deserializer, Serializer};

    pub(super) fn name(v: f64) -> &'static str {
        if v.is_nan() {
            "NaN"
        } else if v > 0.0 {
            "inf"
        } else {
            "-inf"
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    pub(super) enum Num {
        F(f64),
        S(String),
    }

    impl Num {
        pub(super) fn value<E: serde::de::Error>(self) -> Result<f64, E> {
            match self {
                Num::F(v) => Ok(v),
                Num::S(s) => match s.as_str() {
                    "NaN" => Ok(f64::NAN),
                    "inf" => Ok(f64::INFINITY),
                    "-inf" => Ok(f64::NEG_INFINITY),
                    other => Err(E::custom(format!("expected a number, \"NaN\", \"inf\" or \"-inf\", got {other:?}"))),
                },
            }
        }
    }

    pub(super) fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_f64(*v) } else { s.serialize_str(name(*v)) }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Num::deserialize(d)?.value()
    }
}

/// [`num`] for an optional value (`None` is `null`).
mod opt_num {
    use serde::{Deserialize, Deserializer, Serializer};

    use super::num::{Num, name};

    pub(super) fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(v) if v.is_finite() => s.serialize_some(v),
            Some(v) => s.serialize_some(name(*v)),
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        Option::<Num>::deserialize(d)?.map(Num::value).transpose()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test fails

    use super::*;

    fn rec(step: u64) -> MetricsRecord {
        let cvae = step <= 5;
        let t = step as f64;
        MetricsRecord {
            step,
            epoch: step / 4,
            stage: if cvae { Stage::Cvae } else { Stage::Policy },
            lr: 1e-4 / (1.0 + t),
            loss_total: 1.0 / (1.0 + t) + 0.123456789012345,
            loss_distance: (!cvae).then_some(0.3 / t),
            loss_action: Some(0.7 / (t + 0.1)),
            loss_states: None,
            loss_kl: cvae.then_some(1e-7 * t),
            samples_per_s: 1234.5678 + t,
            data_wait_fraction: 0.0125,
            wall_time_s: 3.25 * t,
        }
    }

    fn read(p: &Path) -> Vec<u8> {
        std::fs::read(p).unwrap()
    }

    fn append_raw(p: &Path, bytes: &[u8]) {
        OpenOptions::new().append(true).open(p).unwrap().write_all(bytes).unwrap();
    }

    #[test]
    fn resume_drops_later_records_and_torn_lines_and_matches_an_uninterrupted_run() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        // The uninterrupted run.
        let mut log = MetricsLog::open(&a, None).unwrap();
        for s in 1..=20 {
            log.append(&rec(s)).unwrap();
        }
        log.flush_durable().unwrap();
        drop(log);

        // The crashed run: checkpoint at 10, logged on to 14, killed while writing 15.
        let mut log = MetricsLog::open(&b, None).unwrap();
        for s in 1..=14 {
            log.append(&rec(s)).unwrap();
        }
        drop(log);
        let torn = rec(15).to_json_line();
        append_raw(&b.join(METRICS_JSONL), &torn.as_bytes()[..torn.len() / 2]);
        let row = rec(15).to_csv_row();
        append_raw(&b.join(METRICS_CSV), &row.as_bytes()[..7]);

        let mut log = MetricsLog::open(&b, Some(10)).unwrap();
        assert_eq!(log.len(), 10);
        assert_eq!(log.last_step(), Some(10));
        let steps: Vec<u64> = log.records().unwrap().iter().map(|r| r.step).collect();
        assert_eq!(steps, (1..=10).collect::<Vec<_>>());
        let csv = String::from_utf8(read(&b.join(METRICS_CSV))).unwrap();
        assert_eq!(csv.lines().count(), 11, "header + 10 rows:\n{csv}");
        for s in 11..=20 {
            log.append(&rec(s)).unwrap();
        }
        drop(log);
        assert_eq!(read(&b.join(METRICS_JSONL)), read(&a.join(METRICS_JSONL)));
        assert_eq!(read(&b.join(METRICS_CSV)), read(&a.join(METRICS_CSV)));
        assert_eq!(read_records(&b.join(METRICS_JSONL)).unwrap(), (1..=20).map(rec).collect::<Vec<_>>());
        // No temporary files are left behind.
        let names: Vec<String> =
            std::fs::read_dir(&b).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn a_crash_between_the_two_writes_regenerates_the_missing_csv_row() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let mut log = MetricsLog::open(&a, None).unwrap();
        (1..=6).for_each(|s| log.append(&rec(s)).unwrap());
        drop(log);
        let mut log = MetricsLog::open(&b, None).unwrap();
        (1..=5).for_each(|s| log.append(&rec(s)).unwrap());
        drop(log);
        // Record 6 reached the JSONL, the process died before its CSV row.
        append_raw(&b.join(METRICS_JSONL), format!("{}\n", rec(6).to_json_line()).as_bytes());
        let log = MetricsLog::open(&b, Some(6)).unwrap();
        assert_eq!(log.len(), 6);
        assert_eq!(read(&b.join(METRICS_CSV)), read(&a.join(METRICS_CSV)));
        // A CSV without its header (overwritten by someone) is rebuilt whole from the JSONL.
        std::fs::write(b.join(METRICS_CSV), "garbage\n").unwrap();
        drop(MetricsLog::open(&b, None).unwrap());
        assert_eq!(read(&b.join(METRICS_CSV)), read(&a.join(METRICS_CSV)));
    }

    #[test]
    fn open_without_resume_keeps_everything_but_a_torn_line() {
        let tmp = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::open(tmp.path(), None).unwrap();
        (1..=3).for_each(|s| log.append(&rec(s)).unwrap());
        drop(log);
        append_raw(&tmp.path().join(METRICS_JSONL), b"{\"step\":4,\"ep");
        let mut log = MetricsLog::open(tmp.path(), None).unwrap();
        assert_eq!(log.len(), 3);
        log.append(&rec(4)).unwrap();
        assert_eq!(log.records().unwrap(), (1..=4).map(rec).collect::<Vec<_>>());
    }

    #[test]
    fn non_finite_and_missing_values_round_trip() {
        let tmp = tempfile::tempdir().unwrap();
        let mut r = rec(7);
        r.loss_total = f64::NAN;
        r.loss_action = Some(f64::INFINITY);
        r.loss_kl = Some(f64::NEG_INFINITY);
        r.loss_distance = None;
        let json = r.to_json_line();
        assert!(json.contains("\"loss_total\":\"NaN\"") && json.contains("\"loss_distance\":null"), "{json}");
        let mut log = MetricsLog::open(tmp.path(), None).unwrap();
        log.append(&r).unwrap();
        let back = &log.records().unwrap()[0];
        assert!(back.loss_total.is_nan());
        assert_eq!((back.loss_action, back.loss_kl, back.loss_distance), (r.loss_action, r.loss_kl, None));
        assert_eq!(
            r.to_csv_row(),
            format!("7,1,policy,{},NaN,,inf,,-inf,{},0.0125,22.75", 1e-4 / 8.0, 1234.5678 + 7.0),
            "CSV columns follow the header"
        );
        assert_eq!(CSV_HEADER.split(',').count(), r.to_csv_row().split(',').count());
    }

    #[test]
    fn steps_never_go_backwards() {
        let tmp = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::open(tmp.path(), None).unwrap();
        log.append(&rec(5)).unwrap();
        log.append(&rec(5)).unwrap();
        assert!(matches!(log.append(&rec(4)), Err(ReportError::StepOrder { step: 4, last: 5 })));
    }

    #[test]
    fn corrupt_and_absurd_lines_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join(METRICS_JSONL);
        std::fs::write(&p, format!("{}\nnot json\n", rec(1).to_json_line())).unwrap();
        assert!(matches!(MetricsLog::open(tmp.path(), None), Err(ReportError::BadLine { line: 2, .. })));
        assert!(matches!(read_records(&p), Err(ReportError::BadLine { line: 2, .. })));
        // Untouched: a complete bad line is never silently deleted.
        assert!(String::from_utf8(read(&p)).unwrap().ends_with("not json\n"));

        let mut long = format!("{}\n", rec(1).to_json_line());
        long.push_str(&"x".repeat(MAX_LINE_BYTES + 10));
        long.push('\n');
        std::fs::write(&p, long).unwrap();
        assert!(matches!(read_records(&p), Err(ReportError::LineTooLong { line: 2, .. })));
        assert!(matches!(MetricsLog::open(tmp.path(), None), Err(ReportError::LineTooLong { .. })));
        assert!(read_records(&tmp.path().join("missing.jsonl")).unwrap().is_empty());
    }
}
