//! The bad-input corpus (`tests/bad_inputs/`, listed in its `manifest.json`): every file is fed
//! to the `fr` command and flag its entry names, with good values for every other argument.
//! Each must give exit code 2, exactly one line on stderr that names the file and contains every
//! expected fragment, no panic, and nothing left in the output location; with `--json`, one JSON
//! object with the error's kind, message and exit code.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn bad_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/bad_inputs")
}

#[derive(serde::Deserialize)]
struct Manifest {
    cases: Vec<Case>,
}

#[derive(serde::Deserialize)]
struct Case {
    file: String,
    command: String,
    flag: String,
    expect: Vec<String>,
    #[serde(default)]
    args: BTreeMap<String, String>,
    /// Made at test time: the trained rig with this merged into it.
    #[serde(default)]
    rig_patch: Option<serde_json::Value>,
    /// Made at test time: a sparse file of this many zero bytes.
    #[serde(default)]
    sparse_len: Option<u64>,
}

/// `patch` merged into `base`: objects key by key, recursively; anything else replaced.
fn merge(base: &mut serde_json::Value, patch: &serde_json::Value) {
    match (base, patch) {
        (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
            for (k, v) in p {
                merge(b.entry(k.clone()).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, p) => *b = p.clone(),
    }
}

/// Good arguments for `command`, output under `out`, as (flag, value) pairs in order.
fn base_args(command: &str, out: &Path, rig: &Path) -> Vec<(String, String)> {
    let a = |p: &str| assets().join(p).display().to_string();
    let o = |f: &str| out.join(f).display().to_string();
    let v: Vec<(&str, String)> = match command {
        "register" => vec![
            ("--src", a("ict_face/ict_face_neutral.obj")),
            ("--src-landmarks", a("ict_face/landmarks.json")),
            ("--tgt", a("cases/ict_remesh_clean/case_001/target.obj")),
            ("--out", o("reg")),
        ],
        "texture" => vec![
            ("--registered", a("ict_face/ict_face_neutral.obj")),
            ("--tgt", a("lee_perry_smith/lee_perry_smith.obj")),
            ("--out", o("tex")),
            ("--size", "64".into()),
        ],
        "train-markers" => vec![
            ("--rest", a("ict_face/ict_face_neutral.obj")),
            ("--frames", a("ict_face/ict_face_expressions.glb")),
            ("--regions", a("ict_face/regions.json")),
            ("--markers", a("ict_face/markers.json")),
            ("--out", o("rig.json")),
        ],
        "retarget" => vec![
            ("--src", a("ict_face/ict_face_neutral.obj")),
            ("--registered", a("ict_face/ict_face_neutral.obj")),
            ("--anim", a("ict_face/ict_face_expressions.glb")),
            ("--out", o("retarget.glb")),
        ],
        "animate" => vec![("--rig", rig.display().to_string()), ("--markers", a("ict_face/markers.json")), ("--out", o("anim.glb"))],
        other => panic!("manifest: unknown command {other}"),
    };
    v.into_iter().map(|(f, x)| (f.to_string(), x)).collect()
}

/// A rig trained once on the bundled ICT assets, for the `animate` cases.
fn train_rig(dir: &Path) -> PathBuf {
    let rig = dir.join("rig.json");
    let a = |p: &str| assets().join(p);
    let o = fr(&[
        "train-markers",
        "--quiet",
        "--rest",
        s(&a("ict_face/ict_face_neutral.obj")),
        "--frames",
        s(&a("ict_face/ict_face_expressions.glb")),
        "--regions",
        s(&a("ict_face/regions.json")),
        "--markers",
        s(&a("ict_face/markers.json")),
        "--out",
        s(&rig),
    ]);
    assert!(o.status.success(), "training the rig: {}", String::from_utf8_lossy(&o.stderr));
    rig
}

#[test]
fn every_bad_input_gives_exit_2_one_line_and_no_output() {
    let bad = bad_dir();
    let manifest: Manifest = serde_json::from_str(&std::fs::read_to_string(bad.join("manifest.json")).unwrap()).unwrap();
    assert!(manifest.cases.len() >= 50, "the corpus must hold at least 50 bad inputs, has {}", manifest.cases.len());
    let root = scratch("corpus");
    let rig = manifest.cases.iter().any(|c| c.command == "animate").then(|| train_rig(&root));
    let mut failures = Vec::new();
    for (k, case) in manifest.cases.iter().enumerate() {
        let out = root.join(format!("case_{k:03}"));
        std::fs::create_dir_all(&out).unwrap();
        let file = match &case.rig_patch {
            Some(patch) => {
                let rig_path = rig.as_deref().expect("a trained rig");
                let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(rig_path).unwrap()).unwrap();
                merge(&mut v, patch);
                let dir = root.join("derived");
                std::fs::create_dir_all(&dir).unwrap();
                let p = dir.join(Path::new(&case.file).file_name().unwrap());
                std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
                p
            }
            None => match case.sparse_len {
                Some(n) => {
                    let dir = root.join("derived");
                    std::fs::create_dir_all(&dir).unwrap();
                    let p = dir.join(Path::new(&case.file).file_name().unwrap());
                    std::fs::File::create(&p).unwrap().set_len(n).unwrap();
                    p
                }
                None => bad.join(&case.file),
            },
        };
        if !case.file.contains("does_not_exist") {
            assert!(file.exists(), "{} is listed in the manifest but missing", case.file);
        }
        let mut args = base_args(&case.command, &out, rig.as_deref().unwrap_or(Path::new("rig.json")));
        let subst = |v: &str| v.replace("{bad}", s(&bad));
        let mut set = |flag: &str, value: String| match args.iter_mut().find(|(f, _)| f == flag) {
            Some(slot) => slot.1 = value,
            None => args.push((flag.to_string(), value)),
        };
        for (f, v) in &case.args {
            set(f, subst(v));
        }
        set(&case.flag, file.display().to_string());
        let mut argv: Vec<String> = vec![case.command.clone()];
        for (f, v) in args {
            argv.push(f);
            argv.push(v);
        }
        let argv: Vec<&str> = argv.iter().map(String::as_str).collect();
        let o = fr(&argv);
        let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
        let name = Path::new(&case.file).file_name().unwrap().to_string_lossy().to_string();
        let mut problems = Vec::new();
        if o.status.code() != Some(2) {
            problems.push(format!("exit code {:?}", o.status.code()));
        }
        if err.contains("panicked") || err.contains("RUST_BACKTRACE") {
            problems.push("panic".to_string());
        }
        if err.lines().count() != 1 {
            problems.push(format!("{} stderr lines", err.lines().count()));
        }
        let lower = err.to_lowercase();
        if !lower.contains(&name.to_lowercase()) {
            problems.push(format!("does not name {name}"));
        }
        for m in &case.expect {
            if !lower.contains(&m.to_lowercase()) {
                problems.push(format!("lacks {m:?}"));
            }
        }
        let left: Vec<String> = std::fs::read_dir(&out).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().to_string()).collect();
        if !left.is_empty() {
            problems.push(format!("left behind in the output folder: {left:?}"));
        }
        // The same with --json: one JSON object with the kind, the file and the exit code.
        let mut jargv = vec!["--json"];
        jargv.extend(&argv);
        let oj = fr(&jargv);
        let jerr = String::from_utf8_lossy(&oj.stderr).trim_end().to_string();
        match serde_json::from_str::<serde_json::Value>(&jerr) {
            Ok(v) => {
                let e = &v["error"];
                if oj.status.code() != Some(2) || e["exit_code"] != 2 {
                    problems.push(format!("--json: exit code {:?} / {}", oj.status.code(), e["exit_code"]));
                }
                if !e["kind"].is_string() || !e["message"].as_str().is_some_and(|m| m.to_lowercase().contains(&name.to_lowercase())) {
                    problems.push(format!("--json: kind or message missing: {jerr}"));
                }
            }
            Err(x) => problems.push(format!("--json: not one JSON object ({x}): {jerr}")),
        }
        eprintln!("{:50} {}", case.file, err);
        if !problems.is_empty() {
            failures.push(format!("{} ({} {}): {} — stderr: {err}", case.file, case.command, case.flag, problems.join("; ")));
        }
    }
    let _ = std::fs::remove_dir_all(root.join("derived"));
    assert!(failures.is_empty(), "{} of {} bad inputs misbehave:\n{}", failures.len(), manifest.cases.len(), failures.join("\n"));
}

/// Files in `dir` (names), sorted.
fn names_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).map(|rd| rd.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().to_string()).collect()).unwrap_or_default();
    v.sort();
    v
}

fn register_args<'a>(src: &'a Path, lm: &'a Path, tgt: &'a Path, out: &'a Path) -> Vec<&'a str> {
    vec!["register", "--quiet", "--src", s(src), "--src-landmarks", s(lm), "--tgt", s(tgt), "--out", s(out)]
}

#[test]
fn a_failing_stage_leaves_only_complete_outputs_and_says_which() {
    // The GLB cannot be written (a folder holds its name): the stage fails after registered.obj
    // was written. Nothing may be half-written, and the message must say what is complete.
    let d = scratch("failing-stage");
    let out = d.join("out");
    std::fs::create_dir_all(out.join("registered.glb")).unwrap();
    let (src, lm) = ict();
    let tgt = assets().join("cases/ict_remesh_clean/case_001/target.obj");
    let o = fr(&register_args(&src, &lm, &tgt, &out));
    let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
    eprintln!("{err}");
    assert_eq!(o.status.code(), Some(1), "a write failure is a runtime failure: {err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("registered.glb"), "{err}");
    assert!(err.contains("complete outputs") && err.contains("registered.obj"), "the message must list the complete outputs: {err}");
    let left = names_in(&out);
    assert!(left.iter().all(|n| !n.ends_with(".tmp")), "temporary files left: {left:?}");
    assert_eq!(left, vec!["registered.glb".to_string(), "registered.obj".to_string()], "only the complete OBJ (and the blocking folder) may be there");
    let fitted = fr_core::io::read_mesh(out.join("registered.obj"), &Default::default()).expect("registered.obj is complete");
    assert_eq!(fitted.positions.len(), 9409);

    // --json lists them too.
    let mut a = vec!["--json"];
    a.extend(register_args(&src, &lm, &tgt, &out));
    let o = fr(&a);
    let v: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stderr).trim()).expect("one JSON object");
    assert_eq!(v["error"]["exit_code"], 1);
    assert_eq!(v["error"]["kind"], "io");
    assert!(v["error"]["file"].as_str().unwrap().ends_with("registered.glb"));
    assert!(v["error"]["complete_outputs"].as_array().unwrap().iter().any(|p| p.as_str().unwrap().ends_with("registered.obj")));
}

#[test]
fn sigint_stops_the_run_without_half_written_outputs() {
    let d = scratch("sigint");
    let out = d.join("out");
    let (src, lm) = ict();
    let tgt = assets().join("lee_perry_smith/lee_perry_smith.obj");
    // 40× the default alignment hypotheses: the run lasts many seconds on any machine, so the
    // signal lands mid-run (a plain registration can finish before a fixed delay).
    let config = d.join("slow.json");
    std::fs::write(&config, r#"{"align": {"rotations": 4000}}"#).unwrap();
    let mut args = register_args(&src, &lm, &tgt, &out);
    args.extend(["--config", s(&config)]);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_fr")).args(&args).stderr(std::process::Stdio::piped()).spawn().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(800));
    let k = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status().expect("kill");
    assert!(k.success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
    eprintln!("{err}");
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.starts_with("fr: interrupted"), "{err}");
    let left = names_in(&out);
    assert!(left.iter().all(|n| !n.ends_with(".tmp")), "temporary files left: {left:?}");
    // Whatever is there is complete and listed.
    for n in &left {
        assert!(err.contains(n.as_str()), "{n} is in the output folder but not listed as complete: {err}");
    }
}

#[test]
fn verbose_adds_the_kind_file_location_and_causes() {
    let d = scratch("verbose");
    let (src, lm) = ict();
    let bad = bad_dir().join("mesh/obj_face_out_of_range.obj");
    let out = d.join("out");
    let mut a = vec!["--verbose"];
    a.extend(register_args(&src, &lm, &bad, &out));
    let o = fr(&a);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    eprintln!("{err}");
    assert_eq!(o.status.code(), Some(2));
    let lines: Vec<&str> = err.lines().collect();
    assert!(lines[0].starts_with("fr: error: ") && lines[0].contains("obj_face_out_of_range.obj"), "{err}");
    for want in ["  kind: parse", "  file: ", "  location: line 4", "  error: ", "  exit code: 2"] {
        assert!(lines.iter().any(|l| l.starts_with(want)), "--verbose lacks {want:?}: {err}");
    }
    // Without --verbose: the first line alone.
    let o = fr(&register_args(&src, &lm, &bad, &out));
    assert_eq!(String::from_utf8_lossy(&o.stderr).trim_end(), lines[0]);
}
