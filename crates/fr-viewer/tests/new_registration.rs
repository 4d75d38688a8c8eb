//! A new registration from loose files dropped on the window (egui_kittest on the real app):
//! roles assigned, "Register" runs fr-core's pipeline in a worker thread with default
//! parameters, the outputs written and opened; wrong drops and failures show an error and
//! leave the session usable.

mod common;

use std::path::{Path, PathBuf};

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use fr_core::pipeline::{InputNames, RegisterInput, RegisterParams};
use fr_viewer::ViewerApp;
use fr_viewer::new_registration::OUTPUTS;

fn harness(dir: Option<PathBuf>) -> Harness<'static, ViewerApp> {
    Harness::builder().with_size(egui::vec2(1100.0, 900.0)).build_eframe(move |cc| ViewerApp::new(cc, dir))
}

/// A dropped file, as the window integration gives it.
#[derive(Debug)]
struct Dropped(PathBuf);

impl egui::DroppedFile for Dropped {
    fn path(&self) -> &Path {
        &self.0
    }
    fn bytes(&self) -> Result<Vec<u8>, String> {
        std::fs::read(&self.0).map_err(|e| e.to_string())
    }
}

fn drop_files(h: &mut Harness<'static, ViewerApp>, files: &[PathBuf]) {
    for f in files {
        h.input_mut().dropped_files.push(std::sync::Arc::new(Dropped(f.clone())));
    }
    h.run();
}

/// The small scene's inputs only (no registration outputs): source.obj (33² vertices),
/// target.obj (49²), source_landmarks.json, target_landmarks.json.
fn small_inputs(name: &str) -> PathBuf {
    let scratch = common::fresh_dir(&format!("{name}-scratch"));
    common::write_small_registration(&scratch);
    let d = common::fresh_dir(name);
    for (from, to) in [
        ("source.obj", "source.obj"),
        ("target.obj", "target.obj"),
        ("source_landmarks.json", "source_landmarks.json"),
        ("landmarks_target.json", "target_landmarks.json"),
    ] {
        std::fs::copy(scratch.join(from), d.join(to)).unwrap();
    }
    d
}

/// Steps until the new registration in flight has finished.
fn wait_registration(h: &mut Harness<'static, ViewerApp>) {
    let t = std::time::Instant::now();
    while h.state().register_job.is_some() {
        assert!(t.elapsed().as_secs() < 300, "the registration did not finish in 300 s");
        h.step();
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    h.run();
}

#[test]
fn dropped_files_register_and_open_like_the_pipeline() {
    let d = small_inputs("newreg-drop");
    let mut h = harness(None);
    h.run();
    // Dropped in an order that says nothing about the roles.
    drop_files(&mut h, &[d.join("target_landmarks.json"), d.join("target.obj"), d.join("source_landmarks.json"), d.join("source.obj")]);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    let nr = h.state().new_reg.clone();
    assert_eq!(PathBuf::from(&nr.source), d.join("source.obj"), "the mesh with fewer vertices is the source");
    assert_eq!(PathBuf::from(&nr.target), d.join("target.obj"));
    assert_eq!(PathBuf::from(&nr.source_landmarks), d.join("source_landmarks.json"));
    assert_eq!(PathBuf::from(&nr.target_landmarks), d.join("target_landmarks.json"));
    assert_eq!(PathBuf::from(&nr.out), d.join("target_fr"));
    assert!(nr.choice_note.as_deref().is_some_and(|n| n.contains("target landmarks lie on the target")), "{:?}", nr.choice_note);
    // Swap is offered and undoable by swapping back.
    h.get_by_label("Swap source/target").click();
    h.run();
    assert_eq!(PathBuf::from(&h.state().new_reg.source), d.join("target.obj"));
    assert_eq!(PathBuf::from(&h.state().new_reg.out), d.join("source_fr"));
    h.get_by_label("Swap source/target").click();
    h.run();
    assert_eq!(PathBuf::from(&h.state().new_reg.out), d.join("target_fr"));

    h.get_by_label("Register").click();
    h.step();
    assert!(h.state().register_job.is_some(), "runs in the background: {:?}", h.state().error);
    h.step();
    h.get_by_label_contains("Registering:");
    wait_registration(&mut h);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    let out = d.join("target_fr");
    for f in OUTPUTS {
        assert!(out.join(f).is_file(), "{f} written");
    }
    let scene = h.state().scene.as_ref().expect("the new registration is open");
    assert_eq!(scene.files.dir, out);
    assert!(scene.files.source.ends_with("source.obj") && scene.files.target.ends_with("target.obj"));

    // The same as fr-core's pipeline with default parameters on the same inputs.
    let read = |n: &str| fr_core::io::read_mesh_default(d.join(n)).unwrap();
    let (source, target) = (read("source.obj"), read("target.obj"));
    let sl = fr_core::io::read_source_landmarks(d.join("source_landmarks.json")).unwrap();
    let tl = fr_core::io::read_target_landmarks(d.join("target_landmarks.json")).unwrap();
    let names = InputNames { source: "s".into(), source_landmarks: "sl".into(), target: "t".into(), target_landmarks: Some("tl".into()) };
    let input = RegisterInput { source: &source, source_landmarks: &sl, target: &target, target_landmarks: Some(&tl), names };
    // What `fr register` does by default: the built-in face prior in refined mode.
    let basis = fr_core::io::job::default_basis(RegisterParams::default().mode, &source, &sl).unwrap();
    let reg = fr_core::pipeline::register_with_basis(&input, Some(&basis), &RegisterParams::default(), None).unwrap();
    assert_eq!(scene.fitted.positions, reg.fitted.positions, "fitted vertices equal the pipeline's");
    assert_eq!(scene.target_landmarks, reg.target_landmarks);
    assert_eq!(serde_json::to_value(scene.register_params().unwrap()).unwrap(), serde_json::to_value(RegisterParams::default()).unwrap());
    assert_ne!(reg.fitted.positions, source.positions, "the fit moved the source");
    let glb = fr_core::io::read_mesh_default(out.join("registered.glb")).unwrap();
    assert_eq!(glb.triangles, source.triangles);

    // The next default output folder is a new one, never the one just written.
    assert_eq!(PathBuf::from(&h.state().new_reg.out), d.join("target_fr_2"));

    // And the same files, byte for byte, as `fr register` (the workspace's binary) on them.
    let cli = d.join("cli_out");
    let status = std::process::Command::new(fr_binary())
        .args(["register", "--quiet", "--src"])
        .arg(d.join("source.obj"))
        .arg("--tgt")
        .arg(d.join("target.obj"))
        .arg("--src-landmarks")
        .arg(d.join("source_landmarks.json"))
        .arg("--tgt-landmarks")
        .arg(d.join("target_landmarks.json"))
        .arg("--out")
        .arg(&cli)
        .status()
        .unwrap();
    assert!(status.success());
    for f in ["registered.obj", "registered.glb", "landmarks_target.json"] {
        assert!(std::fs::read(out.join(f)).unwrap() == std::fs::read(cli.join(f)).unwrap(), "{f} differs from fr register's");
    }
}

/// The workspace's `fr` binary (`cargo build -p fr-cli`; `cargo test --workspace` builds it).
fn fr_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let fr = exe.parent().and_then(Path::parent).unwrap().join(format!("fr{}", std::env::consts::EXE_SUFFIX));
    assert!(fr.is_file(), "{} is missing: build it first (cargo build -p fr-cli)", fr.display());
    fr
}

#[test]
fn wrong_drops_and_failures_show_an_error_and_keep_the_session() {
    let open = common::fresh_dir("newreg-open");
    common::write_small_registration(&open);
    let d = small_inputs("newreg-bad");
    std::fs::copy(d.join("source_landmarks.json"), d.join("source_landmarks_2.json")).unwrap();
    std::fs::write(d.join("corrupt.obj"), "v 0 0 0\nv 1 0\nf 1 2 3\n").unwrap();
    let mut h = harness(Some(open.clone()));
    h.run();
    assert!(h.state().error.is_none(), "{:?}", h.state().error);

    // Two source landmark files.
    drop_files(&mut h, &[d.join("source.obj"), d.join("source_landmarks.json"), d.join("source_landmarks_2.json")]);
    let e = h.state().error.clone().unwrap_or_default();
    assert!(e.contains("two source landmark files") && e.contains("source_landmarks_2.json"), "{e}");
    assert_eq!(h.state().new_reg.source, "", "nothing assigned from a wrong drop");
    h.get_by_label_contains("two source landmark files");
    // A corrupt mesh: the error names it.
    drop_files(&mut h, &[d.join("corrupt.obj"), d.join("target.obj")]);
    let e = h.state().error.clone().unwrap_or_default();
    assert!(e.contains("corrupt.obj"), "{e}");
    assert_eq!(h.state().new_reg.target, "");
    // A file of no role.
    std::fs::write(d.join("notes.txt"), "x").unwrap();
    drop_files(&mut h, &[d.join("notes.txt"), d.join("target.obj")]);
    assert!(h.state().error.as_deref().is_some_and(|e| e.contains("notes.txt")), "{:?}", h.state().error);
    // Register with a field missing: refused, says which.
    drop_files(&mut h, &[d.join("source.obj"), d.join("target.obj")]);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    h.get_by_label("Register").click();
    h.run();
    assert!(h.state().error.as_deref().is_some_and(|e| e.contains("source landmarks")), "{:?}", h.state().error);
    assert!(h.state().register_job.is_none());
    // Output folder over an input: refused.
    drop_files(&mut h, &[d.join("source_landmarks.json")]);
    h.state_mut().new_reg.out = d.display().to_string();
    h.state_mut().new_reg.out_edited = true;
    std::fs::copy(d.join("source.obj"), d.join("registered.obj")).unwrap();
    h.state_mut().new_reg.source = d.join("registered.obj").display().to_string();
    h.get_by_label("Register").click();
    h.run();
    assert!(h.state().error.as_deref().is_some_and(|e| e.contains("would overwrite the input")), "{:?}", h.state().error);
    // A pipeline failure (source landmarks for another mesh): shown, nothing written.
    let sl = fr_core::io::read_source_landmarks(d.join("source_landmarks.json")).unwrap();
    let far: Vec<_> = sl
        .into_iter()
        .map(|mut l| {
            l.vertex += 1_000_000;
            l
        })
        .collect();
    fr_core::io::write_source_landmarks(d.join("other_landmarks.json"), &far).unwrap();
    let out = d.join("failed_out");
    let nr = &mut h.state_mut().new_reg;
    nr.source = d.join("source.obj").display().to_string();
    nr.source_landmarks = d.join("other_landmarks.json").display().to_string();
    nr.out = out.display().to_string();
    h.get_by_label("Register").click();
    h.step();
    wait_registration(&mut h);
    let e = h.state().error.clone().unwrap_or_default();
    assert!(e.starts_with("registration failed") && e.contains("other_landmarks.json"), "{e}");
    assert!(!out.join("report.json").exists() && !out.join("registered.obj").exists(), "nothing written");

    // The session is still usable: the open registration is kept and a folder still opens.
    assert_eq!(h.state().scene.as_ref().unwrap().files.dir, open);
    h.get_by_label("Wireframe overlay").click();
    h.run();
    assert!(h.state().scene.as_ref().unwrap().view.wireframe);
    drop_files(&mut h, &[open.join("report.json")]);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
}

#[test]
fn roles_from_content_and_uvs() {
    use fr_viewer::new_registration::{Role, classify, default_out};
    let d = small_inputs("newreg-roles");
    assert_eq!(classify(&d.join("source_landmarks.json")).unwrap(), Role::SourceLandmarks);
    assert_eq!(classify(&d.join("target_landmarks.json")).unwrap(), Role::TargetLandmarks);
    assert_eq!(classify(&d.join("source.obj")).unwrap(), Role::Mesh);
    std::fs::write(d.join("other.json"), r#"{"foo": 1}"#).unwrap();
    assert!(classify(&d.join("other.json")).unwrap_err().contains("other.json"));
    // Of two meshes, the one with UVs is the source even when it has more vertices.
    let mut target = fr_core::io::read_mesh_default(d.join("target.obj")).unwrap();
    let n = target.positions.len();
    target.uv = Some(fr_core::UvChannel { coords: vec![glam::DVec2::ZERO; n], triangles: target.triangles.clone() });
    fr_core::io::write_obj(d.join("uv.obj"), &target, None).unwrap();
    let mut nr = fr_viewer::new_registration::NewRegistration::default();
    nr.assign(&[d.join("source.obj"), d.join("uv.obj")]).unwrap();
    assert_eq!(PathBuf::from(&nr.source), d.join("uv.obj"));
    assert!(nr.choice_note.as_deref().unwrap().contains("texture coordinates"));
    // Without UVs on either: the one with fewer vertices.
    let mut nr = fr_viewer::new_registration::NewRegistration::default();
    nr.assign(&[d.join("target.obj"), d.join("source.obj")]).unwrap();
    assert_eq!(PathBuf::from(&nr.source), d.join("source.obj"));
    assert!(nr.choice_note.as_deref().unwrap().contains("fewer vertices"));
    // Target landmarks decide over UVs: they lie on target.obj, so uv.obj (its copy with UVs) and
    // target.obj are both on them; with source.obj, source.obj is the source.
    let mut nr = fr_viewer::new_registration::NewRegistration::default();
    nr.assign(&[d.join("uv.obj"), d.join("source.obj"), d.join("target_landmarks.json")]).unwrap();
    assert_eq!(PathBuf::from(&nr.source), d.join("source.obj"));
    assert!(nr.choice_note.as_deref().unwrap().contains("target landmarks lie on the target"));
    std::fs::create_dir_all(d.join("source_fr")).unwrap();
    assert_eq!(default_out(&d.join("source.obj")), d.join("source_fr_2"));
}

#[test]
fn ict_face_onto_a_bundled_scan_from_dropped_files() {
    let a = common::assets();
    let case = a.join("cases/ict_remesh_clean/case_000");
    let (src, tgt, slp, tlp) =
        (a.join("ict_face/ict_face_neutral.obj"), case.join("target.obj"), a.join("ict_face/landmarks.json"), case.join("target_landmarks.json"));
    let mut h = harness(None);
    h.run();
    drop_files(&mut h, &[tgt.clone(), slp.clone(), src.clone(), tlp.clone()]);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    assert_eq!(PathBuf::from(&h.state().new_reg.source), src, "{:?}", h.state().new_reg.choice_note);
    assert_eq!(PathBuf::from(&h.state().new_reg.target), tgt);
    assert_eq!(PathBuf::from(&h.state().new_reg.out), case.join("target_fr"), "default: a new folder next to the target");
    // Not into the bundled assets: another output folder, typed.
    let out = common::fresh_dir("newreg-ict").join("out");
    h.state_mut().new_reg.out = out.display().to_string();
    h.state_mut().new_reg.out_edited = true;
    h.get_by_label("Register").click();
    h.step();
    wait_registration(&mut h);
    assert!(h.state().error.is_none(), "{:?}", h.state().error);
    let scene = h.state().scene.as_ref().expect("opened");
    assert_eq!(scene.files.dir, out);
    let read = |p: &Path| fr_core::io::read_mesh_default(p).unwrap();
    let (source, target) = (read(&src), read(&tgt));
    let sl = fr_core::io::read_source_landmarks(&slp).unwrap();
    let tl = fr_core::io::read_target_landmarks(&tlp).unwrap();
    let names = InputNames { source: "s".into(), source_landmarks: "sl".into(), target: "t".into(), target_landmarks: Some("tl".into()) };
    let input = RegisterInput { source: &source, source_landmarks: &sl, target: &target, target_landmarks: Some(&tl), names };
    // What `fr register` does by default: the built-in face prior in refined mode.
    let basis = fr_core::io::job::default_basis(RegisterParams::default().mode, &source, &sl).unwrap();
    let reg = fr_core::pipeline::register_with_basis(&input, Some(&basis), &RegisterParams::default(), None).unwrap();
    assert_eq!(scene.fitted.positions.len(), 9409);
    assert_eq!(scene.fitted.positions, reg.fitted.positions, "fitted vertices equal the pipeline's");
    assert!(!case.join("target_fr").exists(), "nothing written into the assets");
}
