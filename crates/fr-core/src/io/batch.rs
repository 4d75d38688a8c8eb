//! Batches of registration jobs (`fr batch`, Python's `fr.distributed`): the manifest, the
//! content hash that makes a rerun skip finished jobs, and one job run into `OUT/<id>/`.
//!
//! A manifest is CSV (a header `id,src,tgt,src_landmarks[,tgt_landmarks][,config][,texture]`,
//! one job a line, no quoting) or JSONL (one object a line with the same keys; `texture` a
//! boolean). Paths are relative to the manifest's folder. A job writes exactly what
//! `fr register --out OUT/<id>` writes, its report with an `input_hash`; a job whose folder
//! already holds a complete output with the same hash is skipped.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::job::{RegisterFiles, TextureOptions, read_job_inputs, write_job_folder};
use super::output::{self, RunInfo};
use super::{display, read_limited};
use crate::pipeline::Mode;
use crate::{Error, Result};

/// One job of a manifest.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchJob {
    /// The job's id: its output folder's name.
    pub id: String,
    /// Its inputs and options.
    pub files: RegisterFiles,
}

/// How a job ended, one line of `OUT/batch.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// The job's id.
    pub id: String,
    /// `ok`, `failed` or `skipped` (its outputs were there for the same inputs and options).
    pub status: String,
    /// Wall time of the job, seconds.
    pub seconds: f64,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<JobError>,
}

/// A failed job's error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobError {
    /// fr-core's error kind (`parse`, `io`, `invalid_mesh`, …, or `panic`).
    pub kind: String,
    /// The one-line message.
    pub message: String,
}

/// The manifest columns (JSONL keys), required ones first.
const COLUMNS: [&str; 7] = ["id", "src", "tgt", "src_landmarks", "tgt_landmarks", "config", "texture"];
const REQUIRED: usize = 4;

/// Reads a manifest (`.csv` or `.jsonl`): every job, checked (ids unique and usable as folder
/// names, required fields present). Errors name the manifest and the line.
pub fn read_manifest(path: &Path) -> Result<Vec<BatchJob>> {
    let bytes = read_limited(path, super::Limits::default().max_json_bytes)?;
    let text = String::from_utf8(bytes).map_err(|_| Error::parse(path, None, "not UTF-8 text"))?;
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let rows = match ext.as_str() {
        "csv" => csv_rows(path, &text)?,
        "jsonl" => jsonl_rows(path, &text)?,
        _ => return Err(Error::input(display(path), "unknown manifest format (expected .csv or .jsonl)")),
    };
    let base = path.parent().unwrap_or(Path::new("."));
    let mut jobs: Vec<BatchJob> = Vec::with_capacity(rows.len());
    for (line, row) in rows {
        let job = job_of(path, base, line, row)?;
        if jobs.iter().any(|j| j.id == job.id) {
            return Err(Error::parse(path, Some(format!("line {line}")), format!("duplicate job id `{}`", job.id)));
        }
        jobs.push(job);
    }
    if jobs.is_empty() {
        return Err(Error::input(display(path), "the manifest has no jobs"));
    }
    Ok(jobs)
}

/// One manifest line: its number and its fields (column → value, empty values dropped).
type Row = (usize, Vec<(String, String)>);

fn csv_rows(path: &Path, text: &str) -> Result<Vec<Row>> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    let Some((_, head)) = lines.next() else { return Ok(Vec::new()) };
    let header: Vec<String> = head.split(',').map(|c| c.trim().to_string()).collect();
    check_columns(path, 1, header.iter().map(String::as_str))?;
    let mut rows = Vec::new();
    for (n, l) in lines {
        if l.contains('"') {
            return Err(Error::parse(path, Some(format!("line {n}")), "quoted CSV fields are not supported"));
        }
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        if cells.len() != header.len() {
            return Err(Error::parse(path, Some(format!("line {n}")), format!("{} fields, the header has {}", cells.len(), header.len())));
        }
        rows.push((n, header.iter().cloned().zip(cells.iter().map(|c| c.to_string())).filter(|(_, v)| !v.is_empty()).collect()));
    }
    Ok(rows)
}

fn jsonl_rows(path: &Path, text: &str) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    for (i, l) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let at = || Some(format!("line {}", i + 1));
        let v: serde_json::Value = serde_json::from_str(l).map_err(|e| Error::parse(path, at(), format!("not JSON: {e}")))?;
        let obj = v.as_object().ok_or_else(|| Error::parse(path, at(), "expected a JSON object"))?;
        check_columns(path, i + 1, obj.keys().map(String::as_str))?;
        let mut fields = Vec::new();
        for (k, v) in obj {
            let s = match v {
                serde_json::Value::String(s) => s.clone(),
                serde_json::Value::Bool(b) => b.to_string(),
                serde_json::Value::Null => continue,
                other => return Err(Error::parse(path, at(), format!("`{k}`: expected a string, found {other}"))),
            };
            if !s.is_empty() {
                fields.push((k.clone(), s));
            }
        }
        rows.push((i + 1, fields));
    }
    Ok(rows)
}

fn check_columns<'a>(path: &Path, line: usize, names: impl Iterator<Item = &'a str>) -> Result<()> {
    for n in names {
        if !COLUMNS.contains(&n) {
            return Err(Error::parse(path, Some(format!("line {line}")), format!("unknown column `{n}` (expected {})", COLUMNS.join(", "))));
        }
    }
    Ok(())
}

fn job_of(path: &Path, base: &Path, line: usize, row: Vec<(String, String)>) -> Result<BatchJob> {
    let at = || Some(format!("line {line}"));
    let get = |k: &str| row.iter().find(|(c, _)| c == k).map(|(_, v)| v.as_str());
    for k in &COLUMNS[..REQUIRED] {
        if get(k).is_none() {
            return Err(Error::parse(path, at(), format!("missing `{k}`")));
        }
    }
    let id = get("id").unwrap_or_default().to_string();
    let safe = id.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c)) && !id.starts_with('.');
    if !safe {
        return Err(Error::parse(path, at(), format!("job id `{id}`: only letters, digits, `.`, `_`, `-` (not first) can name its folder")));
    }
    let texture = match get("texture").map(str::to_ascii_lowercase).as_deref() {
        None | Some("0" | "false" | "no") => false,
        Some("1" | "true" | "yes") => true,
        Some(other) => return Err(Error::parse(path, at(), format!("texture `{other}`: expected true or false"))),
    };
    let p = |k: &str| get(k).map(|v| base.join(v));
    let files = RegisterFiles {
        src: p("src").unwrap_or_default(),
        tgt: p("tgt").unwrap_or_default(),
        src_landmarks: p("src_landmarks").unwrap_or_default(),
        tgt_landmarks: p("tgt_landmarks"),
        src_basis: Vec::new(),
        config: p("config"),
        mode: Mode::Refined,
        texture: texture.then(TextureOptions::default),
        prior: true,
        prior_cache: None,
        confidence_colors: false,
    };
    Ok(BatchJob { id, files })
}

/// The content hash of a job's inputs and options (hex SHA-256): fr-core's version, the bytes of
/// every input file named, the mode and the texture options. (Files an input refers to itself,
/// such as an OBJ's MTL and texture image, are not part of it.)
pub fn input_hash(files: &RegisterFiles) -> Result<String> {
    let mut h = Sha256::new();
    h.update(format!("fr register v{}\n", crate::VERSION));
    let named: [(&str, Option<&Path>); 5] = [
        ("src", Some(&files.src)),
        ("tgt", Some(&files.tgt)),
        ("src_landmarks", Some(&files.src_landmarks)),
        ("tgt_landmarks", files.tgt_landmarks.as_deref()),
        ("config", files.config.as_deref()),
    ];
    let basis = files.src_basis.iter().map(|p| ("src_basis", Some(p.as_path())));
    for (label, p) in named.into_iter().chain(basis) {
        let bytes = match p {
            Some(p) => read_limited(p, super::Limits::default().max_file_bytes)?,
            None => Vec::new(),
        };
        h.update(format!("{label} {} {}\n", p.is_some(), bytes.len()));
        h.update(&bytes);
    }
    h.update(format!("mode {:?} texture {:?} prior {}\n", files.mode, files.texture, files.prior));
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// True when `dir` holds a complete registration folder whose report has `hash`.
pub fn is_done(dir: &Path, hash: &str) -> bool {
    let Ok(Some(report)) = output::read_report(dir) else { return false };
    let listed = report.get("outputs").and_then(|o| o.as_array()).map(|o| o.iter().all(|n| n.as_str().is_some_and(|n| dir.join(n).is_file())));
    report.get("input_hash").and_then(|h| h.as_str()) == Some(hash) && listed == Some(true)
}

/// Runs one job into `out/<id>/` (skipped when done, see [`is_done`]) on `threads` worker
/// threads (written in its report) and says how it ended. Never panics: a panic in the job is a
/// `failed` record of kind `panic`.
pub fn run_job(job: &BatchJob, out: &Path, threads: usize) -> JobRecord {
    let t0 = Instant::now();
    let dir = out.join(&job.id);
    let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<&'static str> {
        let hash = input_hash(&job.files)?;
        if is_done(&dir, &hash) {
            return Ok("skipped");
        }
        let inputs = read_job_inputs(&job.files, Some(&dir))?;
        let read_seconds = t0.elapsed().as_secs_f64();
        let result = crate::job::run(&inputs, None)?;
        let run = RunInfo::new("register", job.files.arguments(), threads);
        write_job_folder(&dir, &result, &run, &job.files.report_inputs(), read_seconds, t0, Some(&hash))?;
        Ok("ok")
    }));
    let (status, error) = match ran {
        Ok(Ok(s)) => (s, None),
        Ok(Err(e)) => ("failed", Some(JobError { kind: e.kind().into(), message: e.to_string() })),
        Err(p) => {
            let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
            ("failed", Some(JobError { kind: "panic".into(), message: format!("the job panicked: {msg}") }))
        }
    };
    JobRecord { id: job.id.clone(), status: status.into(), seconds: t0.elapsed().as_secs_f64(), error }
}

/// The output folder of every job of a manifest (for interrupt handling).
pub fn job_dirs(jobs: &[BatchJob], out: &Path) -> Vec<PathBuf> {
    jobs.iter().map(|j| out.join(&j.id)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fr-core-batch-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn csv_and_jsonl_manifests_give_the_same_jobs_with_paths_from_the_manifests_folder() {
        let d = scratch("manifest");
        std::fs::write(d.join("m.csv"), "id,src,tgt,src_landmarks,tgt_landmarks,texture\na,s.obj,t.obj,l.json,,true\nb,s.obj,sub/t.ply,l.json,tl.json,\n")
            .unwrap();
        let jsonl = "{\"id\":\"a\",\"src\":\"s.obj\",\"tgt\":\"t.obj\",\"src_landmarks\":\"l.json\",\"texture\":true}\n\n{\"id\":\"b\",\"src\":\"s.obj\",\"tgt\":\"sub/t.ply\",\"src_landmarks\":\"l.json\",\"tgt_landmarks\":\"tl.json\"}\n";
        std::fs::write(d.join("m.jsonl"), jsonl).unwrap();
        let (c, j) = (read_manifest(&d.join("m.csv")).unwrap(), read_manifest(&d.join("m.jsonl")).unwrap());
        assert_eq!(c, j);
        assert_eq!(c.len(), 2);
        assert_eq!(c[1].files.tgt, d.join("sub/t.ply"));
        assert_eq!(c[1].files.tgt_landmarks, Some(d.join("tl.json")));
        assert_eq!((c[0].files.texture, c[1].files.texture), (Some(TextureOptions::default()), None));
    }

    #[test]
    fn the_input_hash_changes_with_any_input_byte_and_option_only() {
        let d = scratch("hash");
        for (n, t) in [("s.obj", "v 0 0 0\n"), ("t.obj", "v 1 0 0\n"), ("l.json", "{}\n")] {
            std::fs::write(d.join(n), t).unwrap();
        }
        std::fs::write(d.join("m.csv"), "id,src,tgt,src_landmarks\na,s.obj,t.obj,l.json\n").unwrap();
        let job = read_manifest(&d.join("m.csv")).unwrap().remove(0);
        let h = input_hash(&job.files).unwrap();
        assert_eq!(h, input_hash(&job.files).unwrap());
        assert_eq!(h.len(), 64);
        let textured = RegisterFiles { texture: Some(TextureOptions::default()), ..job.files.clone() };
        assert_ne!(h, input_hash(&textured).unwrap());
        std::fs::write(d.join("t.obj"), "v 1 0 1\n").unwrap();
        assert_ne!(h, input_hash(&job.files).unwrap());
        assert!(!is_done(&d.join("a"), &h), "no folder, not done");
    }
}
