//! `fr batch`: a corrupt scan among the jobs is recorded and the others finish; a rerun skips
//! finished jobs; Ctrl-C leaves every finished job intact and a rerun runs only the others.

mod common;

use common::*;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A manifest of `n` ICT → Lee jobs (ids j0…), plus `extra` lines, in `dir`.
fn manifest(dir: &Path, n: usize, extra: &[&str]) -> std::path::PathBuf {
    let a = assets();
    let (src, lm) = (a.join("ict_face/ict_face_neutral.obj"), a.join("ict_face/landmarks.json"));
    let tgt = a.join("lee_perry_smith/lee_perry_smith.obj");
    let mut text = String::from("id,src,tgt,src_landmarks\n");
    for i in 0..n {
        text += &format!("j{i},{},{},{}\n", s(&src), s(&tgt), s(&lm));
    }
    for l in extra {
        text += &format!("{l}\n");
    }
    let p = dir.join("jobs.csv");
    std::fs::write(&p, text).unwrap();
    p
}

fn records(out: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("batch.jsonl")).unwrap();
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn status_of(recs: &[serde_json::Value], id: &str) -> Vec<String> {
    recs.iter().filter(|r| r["id"] == id).map(|r| r["status"].as_str().unwrap().to_string()).collect()
}

#[test]
fn a_corrupt_scan_is_recorded_and_the_other_jobs_finish_then_a_rerun_skips_them() {
    let dir = scratch("batch-corrupt");
    std::fs::write(dir.join("corrupt.obj"), "v 0 0 0\nv 1 0 0\nf 1 2 7\n").unwrap();
    let (src, lm) = ict();
    let m = manifest(&dir, 2, &[&format!("bad,{},corrupt.obj,{}", s(&src), s(&lm))]);
    let out = dir.join("out");
    let o = fr(&["batch", "--quiet", "--manifest", s(&m), "--out", s(&out), "--jobs", "2"]);
    assert_eq!(o.status.code(), Some(1), "a failed job is a runtime failure of the batch: {}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert_eq!(recs.len(), 3);
    assert_eq!(status_of(&recs, "j0"), ["ok"]);
    assert_eq!(status_of(&recs, "j1"), ["ok"]);
    let bad = recs.iter().find(|r| r["id"] == "bad").unwrap();
    assert_eq!(bad["status"], "failed");
    assert_eq!(bad["error"]["kind"], "parse");
    assert!(bad["error"]["message"].as_str().unwrap().contains("corrupt.obj"), "{bad}");
    // Each job's folder is what `fr register` writes (same files, same bytes).
    let single = dir.join("single");
    let tgt = assets().join("lee_perry_smith/lee_perry_smith.obj");
    let o = fr(&["register", "--quiet", "--src", s(&src), "--tgt", s(&tgt), "--src-landmarks", s(&lm), "--out", s(&single)]);
    assert!(o.status.success());
    for f in ["registered.obj", "registered.glb", "landmarks_target.json", "quality.json"] {
        assert!(std::fs::read(out.join("j0").join(f)).unwrap() == std::fs::read(single.join(f)).unwrap(), "{f} differs from fr register's");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("j0/report.json")).unwrap()).unwrap();
    assert_eq!(report["input_hash"].as_str().map(str::len), Some(64));
    // fr-core's reader reads the folder back.
    let back = fr_core::io::output::read_register_folder(&out.join("j0")).unwrap();
    let lms = fr_core::io::read_source_landmarks(&lm).unwrap();
    assert_eq!(back.fitted.positions.len(), fr_core::io::read_mesh_default(&src).unwrap().positions.len());
    assert_eq!(back.target_landmarks.len(), lms.len());
    assert_eq!(back.report["outputs"], report["outputs"]);
    assert!(back.texture.is_none());
    // A rerun skips the finished jobs and retries the failed one.
    let o = fr(&["batch", "--quiet", "--manifest", s(&m), "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(1));
    let recs = records(&out);
    assert_eq!(
        (status_of(&recs, "j0"), status_of(&recs, "j1"), status_of(&recs, "bad")),
        (vec!["skipped".into()], vec!["skipped".into()], vec!["failed".into()])
    );
    // A changed input (the landmarks file) runs the job again.
    let lm2 = dir.join("lm2.json");
    std::fs::write(&lm2, std::fs::read_to_string(&lm).unwrap() + "\n").unwrap();
    let m2 = dir.join("jobs2.csv");
    std::fs::write(&m2, format!("id,src,tgt,src_landmarks\nj0,{},{},{}\n", s(&src), s(&tgt), s(&lm2))).unwrap();
    let o = fr(&["batch", "--quiet", "--manifest", s(&m2), "--out", s(&out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(status_of(&records(&out), "j0"), ["ok"]);
}

#[test]
fn a_bad_manifest_is_a_one_line_error_with_exit_code_2() {
    let dir = scratch("batch-manifest");
    let (src, lm) = ict();
    for (name, text, needle) in [
        ("dup.csv", format!("id,src,tgt,src_landmarks\na,{0},{0},{1}\na,{0},{0},{1}\n", s(&src), s(&lm)), "duplicate job id"),
        ("col.csv", "id,src,tgt,src_landmarks,colour\n".to_string(), "unknown column `colour`"),
        ("id.jsonl", format!("{{\"id\": \"../x\", \"src\": \"{0}\", \"tgt\": \"{0}\", \"src_landmarks\": \"{1}\"}}\n", s(&src), s(&lm)), "job id `../x`"),
        ("miss.csv", "id,src,tgt\na,x,y\n".to_string(), "missing `src_landmarks`"),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        let o = fr(&["batch", "--manifest", s(&p), "--out", s(&dir.join("out"))]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(needle) && err.contains(name) && err.trim().lines().count() == 1, "{name}: {err}");
    }
}

#[test]
fn ctrl_c_leaves_finished_jobs_intact_and_a_rerun_runs_only_the_unfinished_ones() {
    let dir = scratch("batch-sigint");
    let n = 6;
    let m = manifest(&dir, n, &[]);
    let out = dir.join("out");
    let mut child = Command::new(env!("CARGO_BIN_EXE_fr")).args(["batch", "--quiet", "--manifest", s(&m), "--out", s(&out)]).spawn().unwrap();
    let t0 = Instant::now();
    while std::fs::read_to_string(out.join("batch.jsonl")).map_or(0, |t| t.lines().count()) < 2 {
        assert!(t0.elapsed() < Duration::from_secs(300), "no job finished in 300 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let kill = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "interrupted: exit code 130");
    let finished: Vec<String> = records(&out).iter().map(|r| r["id"].as_str().unwrap().to_string()).collect();
    assert!(finished.len() >= 2 && finished.len() < n, "interrupted mid-run: {finished:?}");
    for id in &finished {
        let d = out.join(id);
        for f in ["registered.obj", "registered.glb", "landmarks_target.json", "quality.json", "report.json"] {
            assert!(d.join(f).is_file(), "{id}/{f} missing after Ctrl-C");
        }
    }
    for e in std::fs::read_dir(&out).unwrap().flatten().filter(|e| e.path().is_dir()) {
        let tmps: Vec<_> = std::fs::read_dir(e.path()).unwrap().flatten().filter(|f| f.file_name().to_string_lossy().ends_with(".tmp")).collect();
        assert!(tmps.is_empty(), "temporaries left in {}", e.path().display());
    }
    let o = fr(&["batch", "--quiet", "--manifest", s(&m), "--out", s(&out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = records(&out);
    assert_eq!(recs.len(), n);
    for r in &recs {
        let id = r["id"].as_str().unwrap();
        let want = if finished.iter().any(|f| f == id) { "skipped" } else { "ok" };
        assert_eq!(r["status"], want, "{id} on the rerun");
    }
}
