//! Golden tests: every bundled synthetic case registered and measured against its ground truth
//! (`gt_registered.obj`), plus the real ICT → Lee Perry-Smith pair.
//!
//! Definitions (the registration issue's): D = the target's bounding-box diagonal; IOD = distance
//! between the true outer eye corners (iBUG 36 and 45); correspondence error = ‖registered vertex
//! i − gt vertex i‖ over the covered vertices of `gt.json`; surface error = distance from each
//! face-area vertex to the target's triangles; landmark error = ‖found − true‖ per landmark.
//! Thresholds are the acceptance figures; the ground truth itself measures 0.02–0.03 % D
//! (remeshed) and 0.05–0.06 % D (scans) surface error, from re-triangulation and scan noise.

use std::path::{Path, PathBuf};

use fr_core::io;
use fr_core::landmarks::TargetLandmark;
use fr_core::pipeline::{self, InputNames, Mode, RegisterInput, RegisterParams, Registration};

fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets")
}

struct Case {
    name: String,
    dir: PathBuf,
    scan: bool,
}

fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for group in ["ict_remesh_clean", "ict_remesh_fullrot_expr", "ict_scan_expr"] {
        let g = assets().join("cases").join(group);
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(&g).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
        dirs.sort();
        for d in dirs {
            v.push(Case { name: format!("{group}/{}", d.file_name().unwrap().to_string_lossy()), dir: d, scan: group.contains("scan") });
        }
    }
    assert_eq!(v.len(), 5, "expected the 5 bundled cases");
    v
}

fn run(src: &Path, src_lm: &Path, tgt: &Path, tgt_lm: Option<&Path>, mode: Mode) -> Registration {
    let source = io::read_mesh(src, &io::Limits::default()).unwrap();
    let sl = io::read_source_landmarks(src_lm).unwrap();
    let target = io::read_mesh(tgt, &io::Limits::default()).unwrap();
    let tl = tgt_lm.map(|p| io::read_target_landmarks(p).unwrap());
    let input = RegisterInput {
        source: &source,
        source_landmarks: &sl,
        target: &target,
        target_landmarks: tl.as_deref(),
        names: InputNames { source: src.display().to_string(), source_landmarks: src_lm.display().to_string(), target: tgt.display().to_string(), target_landmarks: tgt_lm.map(|p| p.display().to_string()) },
    };
    pipeline::register(&input, &RegisterParams { mode, ..Default::default() }, None).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn iod(lms: &[TargetLandmark]) -> f64 {
    let p = |n: &str| lms.iter().find(|l| l.name == n).unwrap().point();
    p("ibug_36").distance(p("ibug_45"))
}

struct Measured {
    landmark_iod: f64,
    correspondence_d: f64,
    surface_d: f64,
}

fn measure(case: &Case, reg: &Registration) -> Measured {
    let gt = io::read_mesh(case.dir.join("gt_registered.obj"), &io::Limits::default()).unwrap();
    let gt_json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(case.dir.join("gt.json")).unwrap()).unwrap();
    let covered: Vec<usize> = gt_json["covered_source_vertices"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let target = io::read_mesh(case.dir.join("target.obj"), &io::Limits::default()).unwrap();
    let d = target.bounds().diagonal();
    let corr = median(covered.iter().map(|&i| reg.fitted.positions[i].distance(gt.positions[i])).collect());
    let truth = io::read_target_landmarks(case.dir.join("target_landmarks.json")).unwrap();
    let lm_err = median(
        reg.target_landmarks
            .iter()
            .map(|f| truth.iter().find(|t| t.name == f.name).unwrap().point().distance(f.point()))
            .collect(),
    );
    Measured { landmark_iod: lm_err / iod(&truth), correspondence_d: corr / d, surface_d: reg.report.surface_error.median }
}

fn surface_limit(case: &Case) -> f64 {
    if case.scan { 0.001 } else { 0.0005 }
}

#[test]
fn automatic_registration_meets_the_golden_figures() {
    let src = assets().join("ict_face/ict_face_neutral.obj");
    let src_lm = assets().join("ict_face/landmarks.json");
    let mut failures = Vec::new();
    for case in cases() {
        let refined = run(&src, &src_lm, &case.dir.join("target.obj"), None, Mode::Refined);
        let seed = run(&src, &src_lm, &case.dir.join("target.obj"), None, Mode::Seed);
        let (m, s) = (measure(&case, &refined), measure(&case, &seed));
        eprintln!(
            "{:32} auto: landmark {:.2} % IOD, correspondence {:.3} % D (seed {:.3}), surface {:.4} % D (seed {:.4})",
            case.name,
            100.0 * m.landmark_iod,
            100.0 * m.correspondence_d,
            100.0 * s.correspondence_d,
            100.0 * m.surface_d,
            100.0 * s.surface_d
        );
        if m.landmark_iod > 0.03 {
            failures.push(format!("{}: landmark error {:.2} % IOD > 3 %", case.name, 100.0 * m.landmark_iod));
        }
        if m.correspondence_d > 0.01 {
            failures.push(format!("{}: correspondence {:.3} % D > 1 %", case.name, 100.0 * m.correspondence_d));
        }
        if m.surface_d > surface_limit(&case) {
            failures.push(format!("{}: surface {:.4} % D > {} %", case.name, 100.0 * m.surface_d, 100.0 * surface_limit(&case)));
        }
        if !(m.surface_d < s.surface_d && m.correspondence_d < s.correspondence_d) {
            failures.push(format!("{}: refined does not beat seed", case.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn registration_with_target_landmarks_meets_the_golden_figures() {
    let src = assets().join("ict_face/ict_face_neutral.obj");
    let src_lm = assets().join("ict_face/landmarks.json");
    let mut failures = Vec::new();
    for case in cases() {
        let lm = case.dir.join("target_landmarks.json");
        let reg = run(&src, &src_lm, &case.dir.join("target.obj"), Some(&lm), Mode::Refined);
        let m = measure(&case, &reg);
        eprintln!("{:32} with landmarks: correspondence {:.3} % D, surface {:.4} % D", case.name, 100.0 * m.correspondence_d, 100.0 * m.surface_d);
        if m.correspondence_d > 0.005 {
            failures.push(format!("{}: correspondence {:.3} % D > 0.5 %", case.name, 100.0 * m.correspondence_d));
        }
        if m.surface_d > surface_limit(&case) {
            failures.push(format!("{}: surface {:.4} % D > {} %", case.name, 100.0 * m.surface_d, 100.0 * surface_limit(&case)));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn ict_onto_lee_perry_smith_automatically() {
    let dir = assets().join("lee_perry_smith");
    let reg = run(&assets().join("ict_face/ict_face_neutral.obj"), &assets().join("ict_face/landmarks.json"), &dir.join("lee_perry_smith.obj"), None, Mode::Refined);
    let approx = io::read_target_landmarks(dir.join("landmarks_approx.json")).unwrap();
    let iod = iod(&approx);
    let errs: Vec<f64> = approx.iter().map(|a| reg.target_landmarks.iter().find(|f| f.name == a.name).unwrap().point().distance(a.point()) / iod).collect();
    let lm = median(errs.clone());
    let surf = reg.report.surface_error.median;
    eprintln!("ICT → Lee: 14 approximate landmarks median {:.2} % IOD (max {:.2}), surface median {:.4} % D over {} vertices", 100.0 * lm, 100.0 * errs.iter().cloned().fold(0.0, f64::max), 100.0 * surf, reg.report.surface_error.count);
    assert!(lm <= 0.06, "landmark median {:.2} % IOD", 100.0 * lm);
    assert!(surf <= 0.001, "surface median {:.4} % D", 100.0 * surf);
    assert!(reg.report.surface_error.count > 5000, "face area too small: {}", reg.report.surface_error.count);
}
