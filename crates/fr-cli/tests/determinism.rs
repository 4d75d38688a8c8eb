//! Determinism: the same inputs and options give byte-identical outputs across runs and across
//! thread counts (RAYON_NUM_THREADS=1 vs 2), for `fr register`, `fr texture`, `fr retarget` and
//! `fr animate`. Each command runs three times (1 thread, 2 threads, 2 threads again) and every
//! output file is compared byte for byte; the JSON reports are compared without the fields that
//! are meant to differ (wall times, the thread count, the command line).

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

use fr_core::io;

/// Runs fr with `RAYON_NUM_THREADS=threads`; panics with its stderr on failure.
fn run(threads: &str, args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_fr")).env("RAYON_NUM_THREADS", threads).args(args).output().unwrap();
    assert!(o.status.success(), "fr {args:?} on {threads} threads: {}", String::from_utf8_lossy(&o.stderr));
}

/// Every file under `dir`, relative, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// A JSON report without what legitimately varies between runs: wall times, the thread count,
/// the command line, and the run's own output folder in paths.
fn stable_report(bytes: &[u8], run_dir: &Path) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| !(k.ends_with("seconds") || k == "timings" || k == "threads" || k == "arguments"));
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let text = String::from_utf8_lossy(bytes).replace(&run_dir.display().to_string(), "{out}");
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    strip(&mut v);
    v
}

/// Runs `args(out)` three times (1, 2, 2 threads) into `root/{a,b,c}` and compares every output.
fn assert_deterministic(root: &Path, what: &str, args: impl Fn(&Path) -> Vec<String>) {
    let runs: Vec<PathBuf> = ["a", "b", "c"].iter().map(|r| root.join(format!("{what}_{r}"))).collect();
    for (dir, threads) in runs.iter().zip(["1", "2", "2"]) {
        std::fs::create_dir_all(dir).unwrap();
        let a = args(dir);
        run(threads, &a.iter().map(String::as_str).collect::<Vec<_>>());
    }
    let names = files(&runs[0]);
    assert!(!names.is_empty(), "{what}: no outputs");
    let mut compared = 0;
    for other in &runs[1..] {
        assert_eq!(files(other), names, "{what}: different output files");
        for n in &names {
            let (x, y) = (std::fs::read(runs[0].join(n)).unwrap(), std::fs::read(other.join(n)).unwrap());
            if n.extension().is_some_and(|e| e == "json") && n.to_string_lossy().contains("report") {
                assert_eq!(stable_report(&x, &runs[0]), stable_report(&y, other), "{what}: {} differs", n.display());
            } else {
                assert!(x == y, "{what}: {} differs between runs / thread counts", n.display());
            }
            compared += 1;
        }
    }
    eprintln!("{what}: {} outputs identical over 3 runs (1, 2, 2 threads): {names:?}", compared / 2);
}

fn st(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn register_texture_retarget_and_animate_are_byte_identical_across_runs_and_threads() {
    let root = scratch("determinism");
    let (src, lm) = ict();
    let scan = assets().join("lee_perry_smith/lee_perry_smith.obj");

    // register (the bundled real scan, refined mode, with the texture transfer at a small size).
    assert_deterministic(&root, "register", |out| {
        ["register", "--quiet", "--src", &st(&src), "--src-landmarks", &st(&lm), "--tgt", &st(&scan), "--texture", "--texture-size", "256", "--out", &st(out)]
            .map(String::from)
            .to_vec()
    });
    let registered = root.join("register_a/registered.obj");

    // texture, from that registration.
    assert_deterministic(&root, "texture", |out| {
        ["texture", "--quiet", "--registered", &st(&registered), "--tgt", &st(&scan), "--size", "256", "--out", &st(out)].map(String::from).to_vec()
    });

    // retarget the bundled expressions onto it.
    let glb = assets().join("ict_face/ict_face_expressions.glb");
    assert_deterministic(&root, "retarget", |out| {
        ["retarget", "--quiet", "--src", &st(&src), "--registered", &st(&registered), "--anim", &st(&glb), "--out", &st(&out.join("retargeted.glb"))]
            .map(String::from)
            .to_vec()
    });

    // animate: a rig trained once, driven by smooth marker trajectories.
    let rig = root.join("rig/rig.json");
    std::fs::create_dir_all(rig.parent().unwrap()).unwrap();
    let a = |p: &str| st(&assets().join(p));
    run(
        "2",
        &[
            "train-markers",
            "--quiet",
            "--rest",
            &st(&src),
            "--frames",
            &st(&glb),
            "--regions",
            &a("ict_face/regions.json"),
            "--markers",
            &a("ict_face/markers.json"),
            "--out",
            &st(&rig),
        ],
    );
    let rest = io::read_mesh(&src, &io::Limits::default()).unwrap();
    let markers = io::read_markers(assets().join("ict_face/markers.json")).unwrap();
    let d = rest.bounds().diagonal();
    let traj = io::MarkerTrajectories {
        frames: (0..12).collect(),
        markers: markers.iter().map(|m| m.name.clone()).collect(),
        positions: (0..12)
            .map(|f| {
                markers
                    .iter()
                    .enumerate()
                    .map(|(k, m)| {
                        rest.positions[m.vertex as usize] + 0.004 * d * glam::DVec3::new((f as f64 * 0.5 + k as f64).sin(), (f as f64 * 0.3).cos() - 1.0, 0.0)
                    })
                    .collect()
            })
            .collect(),
    };
    let csv = root.join("traj.csv");
    io::write_marker_csv(&csv, &traj).unwrap();
    assert_deterministic(&root, "animate", |out| {
        ["animate", "--quiet", "--rig", &st(&rig), "--markers", &st(&csv), "--out", &st(&out.join("anim.glb")), "--obj-frames", &st(&out.join("frames"))]
            .map(String::from)
            .to_vec()
    });
}

#[test]
fn expressions_are_byte_identical_across_runs_and_threads() {
    let root = scratch("determinism-expressions");
    let (src, lm) = ict();
    let session = assets().join("sessions/session_000");
    let neutral = session.join("neutral/target.obj");
    // The neutral registered once; each run tracks from it (`--registered`), so this checks the
    // tracking (the registration is checked above).
    let reg = root.join("neutral");
    run("2", &["register", "--quiet", "--src", &st(&src), "--src-landmarks", &st(&lm), "--tgt", &st(&neutral), "--out", &st(&reg)]);
    let scans: Vec<String> = ["jaw_open", "eyes_closed"].iter().map(|k| format!("{k}={}", st(&session.join(k).join("target.obj")))).collect();
    assert_deterministic(&root, "expressions", |out| {
        let mut a: Vec<String> =
            ["expressions", "--quiet", "--src", &st(&src), "--src-landmarks", &st(&lm), "--neutral", &st(&neutral), "--registered", &st(&reg)]
                .map(String::from)
                .to_vec();
        for s in &scans {
            a.extend(["--scan".to_string(), s.clone()]);
        }
        a.extend(["--out".to_string(), st(out)]);
        a
    });
}
