//! `fr batch`: the jobs of a manifest, `--jobs N` at a time, each into `OUT/<id>/` exactly as
//! `fr register` writes it; `OUT/batch.jsonl` records how every job ended (one line a job, as
//! it ends), `OUT/batch_report.json` the run. A failed job never stops the others; a job whose
//! outputs are there for the same inputs and options is skipped, so a rerun after Ctrl-C runs
//! only the unfinished jobs. `--engine ray` hands the manifest to `python -m fr.batch` (Ray).

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::ValueEnum;
use fr_core::io::batch::{self, BatchJob, JobRecord};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::common::{Run, Watched, rayon_threads, usage};

/// Where the jobs run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Engine {
    /// This process, `--jobs` jobs at a time.
    Local,
    /// A Ray cluster, through the Python package (`python -m fr.batch`).
    Ray,
}

/// Arguments of `fr batch`.
#[derive(clap::Args, Debug, Clone)]
pub struct BatchArgs {
    /// The jobs: CSV with the header `id,src,tgt,src_landmarks[,tgt_landmarks][,config][,texture]`
    /// or JSONL objects with those keys; paths relative to the manifest's folder.
    #[arg(long, value_name = "JOBS.csv|JOBS.jsonl")]
    pub manifest: PathBuf,
    /// Output folder: OUT/<id>/ per job, OUT/batch.jsonl, OUT/batch_report.json.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Jobs run at the same time (each on its share of the worker threads).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub jobs: usize,
    /// local: this process; ray: a Ray cluster through `python -m fr.batch` (the Python package
    /// installed, `python3` or $FR_PYTHON).
    #[arg(long, value_enum, default_value_t = Engine::Local)]
    pub engine: Engine,
    /// Ray cluster address (`--engine ray`; default: a local cluster).
    #[arg(long, value_name = "HOST:PORT")]
    pub address: Option<String>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
}

/// `OUT/batch_report.json`.
#[derive(Serialize)]
struct BatchReport<'a> {
    #[serde(flatten)]
    run: Run,
    engine: &'static str,
    manifest: String,
    /// Jobs in the manifest.
    jobs: usize,
    /// Jobs that ran and wrote their folder.
    ok: usize,
    /// Jobs that failed (see batch.jsonl).
    failed: usize,
    /// Jobs skipped: their outputs were there for the same inputs and options.
    skipped: usize,
    /// Jobs run at the same time.
    concurrency: usize,
    /// Wall time of the batch, seconds.
    total_seconds: f64,
    /// Jobs that ran (ok or failed) per minute of wall time.
    jobs_per_minute: f64,
    /// Every job's record, in the order they ended.
    records: &'a [JobRecord],
}

/// The folders `fr batch` writes in (for Ctrl-C: their temporaries are removed, their complete
/// outputs listed): OUT and each job's folder.
pub fn watched(args: &BatchArgs) -> Vec<Watched> {
    let jobs = batch::read_manifest(&args.manifest).unwrap_or_default();
    std::iter::once(Watched::dir(&args.out)).chain(batch::job_dirs(&jobs, &args.out).iter().map(|d| Watched::dir(d))).collect()
}

/// Runs `fr batch`.
pub fn run(args: &BatchArgs, started: Instant) -> Result<()> {
    if args.jobs == 0 {
        return Err(usage("--jobs 0: must be at least 1"));
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(usage(format!("--out {}: exists and is not a folder", args.out.display())));
    }
    if args.engine == Engine::Ray {
        return run_ray(args);
    }
    let jobs = batch::read_manifest(&args.manifest)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create the output folder {}", args.out.display()))?;
    let log_path = args.out.join("batch.jsonl");
    let mut log = std::fs::File::create(&log_path).with_context(|| format!("cannot write {}", log_path.display()))?;
    let bar = progress_bar(jobs.len(), args.quiet);
    let mut records = Vec::with_capacity(jobs.len());
    let workers = args.jobs.min(jobs.len());
    run_jobs(&jobs, &args.out, workers, |r| {
        let line = serde_json::to_string(&r).unwrap_or_default();
        writeln!(log, "{line}").and_then(|()| log.flush()).with_context(|| format!("cannot write {}", log_path.display()))?;
        report_line(&bar, &r, records.len() + 1, jobs.len(), args.quiet);
        records.push(r);
        Ok(())
    })?;
    bar.finish_and_clear();
    let count = |s: &str| records.iter().filter(|r| r.status == s).count();
    let (ok, failed, skipped) = (count("ok"), count("failed"), count("skipped"));
    let total_seconds = started.elapsed().as_secs_f64();
    let report = BatchReport {
        run: Run::new("batch"),
        engine: "local",
        manifest: args.manifest.display().to_string(),
        jobs: jobs.len(),
        ok,
        failed,
        skipped,
        concurrency: workers,
        total_seconds,
        jobs_per_minute: (ok + failed) as f64 * 60.0 / total_seconds.max(1e-9),
        records: &records,
    };
    fr_core::io::write_json(args.out.join("batch_report.json"), &report)?;
    if !args.quiet {
        eprintln!(
            "fr: batch of {} jobs in {total_seconds:.1} s: {ok} ok, {failed} failed, {skipped} skipped ({:.2} jobs/min); records in {}",
            jobs.len(),
            report.jobs_per_minute,
            log_path.display()
        );
    }
    if failed > 0 {
        anyhow::bail!("{failed} of {} jobs failed (see {})", jobs.len(), log_path.display());
    }
    Ok(())
}

/// Runs `jobs` on `workers` threads, each job on its worker's share of the worker threads;
/// `on_record` gets each record as its job ends (on this
/// thread). An error from `on_record` stops handing out jobs.
fn run_jobs(jobs: &[BatchJob], out: &Path, workers: usize, mut on_record: impl FnMut(JobRecord) -> Result<()>) -> Result<()> {
    let next = AtomicUsize::new(0);
    // Each worker has its own share of the threads (outputs do not depend on the count): jobs
    // do not wait on each other's parallel sections.
    let threads = (rayon_threads() / workers).max(1);
    let (tx, rx) = mpsc::channel::<JobRecord>();
    std::thread::scope(|s| {
        for _ in 0..workers {
            let tx = tx.clone();
            let next = &next;
            s.spawn(move || {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build();
                while let Some(job) = jobs.get(next.fetch_add(1, Ordering::SeqCst)) {
                    let record = match &pool {
                        Ok(p) => p.install(|| batch::run_job(job, out, threads)),
                        Err(_) => batch::run_job(job, out, rayon_threads()),
                    };
                    if tx.send(record).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        for r in rx {
            if let Err(e) = on_record(r) {
                next.store(jobs.len(), Ordering::SeqCst);
                return Err(e);
            }
        }
        Ok(())
    })
}

/// A bar with rate and ETA on a terminal (hidden otherwise or with `--quiet`).
fn progress_bar(n: usize, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(n as u64);
    let style = ProgressStyle::with_template("{bar:30} {pos}/{len} jobs  {per_sec}  ETA {eta}  {msg}").unwrap_or_else(|_| ProgressStyle::default_bar());
    b.set_style(style);
    b
}

/// Advances the bar, or (no terminal) prints one line per job unless `quiet`.
fn report_line(bar: &ProgressBar, r: &JobRecord, done: usize, total: usize, quiet: bool) {
    if !bar.is_hidden() {
        bar.set_message(format!("{} {}", r.id, r.status));
        bar.inc(1);
    } else if !quiet {
        let why = r.error.as_ref().map(|e| format!(": {}", e.message)).unwrap_or_default();
        eprintln!("fr batch: [{done}/{total}] {} {} ({:.1} s){why}", r.id, r.status, r.seconds);
    }
}

/// `--engine ray`: `python -m fr.batch` with the same arguments.
fn run_ray(args: &BatchArgs) -> Result<()> {
    let python = std::env::var_os("FR_PYTHON").unwrap_or_else(|| "python3".into());
    let mut cmd = std::process::Command::new(&python);
    cmd.args(["-m", "fr.batch", "--manifest"]).arg(&args.manifest).arg("--out").arg(&args.out).arg("--jobs").arg(args.jobs.to_string());
    if let Some(a) = &args.address {
        cmd.args(["--address", a]);
    }
    if args.quiet {
        cmd.arg("--quiet");
    }
    let status =
        cmd.status().with_context(|| format!("cannot run {} -m fr.batch (is the Python package installed? set FR_PYTHON)", python.to_string_lossy()))?;
    match status.code() {
        Some(0) => Ok(()),
        Some(2) => Err(usage(format!("{} -m fr.batch refused the arguments (see above)", python.to_string_lossy()))),
        other => anyhow::bail!("{} -m fr.batch failed (exit code {other:?})", python.to_string_lossy()),
    }
}
