//! Animation end-to-end figures (issue 4): marker training on the bundled ICT clip, and
//! retargeting the ICT expression blendshapes onto fr's fitted model of a synthetic case whose
//! true target deltas are known (`s·R·δₖ`, `gt.json`).

use std::path::Path;

use fr_core::animation::{self, FoldLayout, Method, RegionSet, RetargetParams, ScaleMode, TrainParams};
use fr_core::io;
use fr_core::pipeline::Mode;
use fr_tests::assets;
use glam::{DMat3, DVec3};

#[test]
fn marker_training_on_the_bundled_clip() {
    let dir = assets().join("ict_face");
    let rest = io::read_mesh(dir.join("ict_face_neutral.obj"), &io::Limits::default()).unwrap();
    let ms = io::read_glb_morph_targets(dir.join("ict_face_expressions.glb"), &io::Limits::default()).unwrap();
    let regions = RegionSet::new(&rest, &io::read_regions(dir.join("regions.json")).unwrap(), "regions.json").unwrap();
    let markers = io::read_markers(dir.join("markers.json")).unwrap();
    let clip = animation::animation_displacements(&ms.deltas, ms.animation.as_ref().unwrap()).unwrap();
    assert_eq!((ms.deltas.len(), clip.len()), (53, 121));
    // Train on the 53 single-expression poses, test on the 121 frames of the clip.
    let rig = animation::train(&rest, "ict", &regions, &markers, &ms.deltas, &clip, &TrainParams::default()).unwrap();
    let t = &rig.training;
    let (seed, ridge, floor) = (t.seed_test.unwrap(), t.ridge_test.unwrap(), t.mvc_floor_test.unwrap());
    eprintln!(
        "marker training: {} markers, {} regions, {} boundary / {} face vertices; held-out (121 clip frames): seed {:.2} %, ridge {:.2} % (λ_rel {:e}), MVC floor from the true boundary {:.2} %; mean displacement {:.4} cm",
        t.markers,
        regions.regions.len(),
        t.boundary_vertices,
        t.face_vertices,
        100.0 * seed.relative,
        100.0 * ridge.relative,
        t.ridge_lambda_rel,
        100.0 * floor.relative,
        ridge.mean_displacement_abs
    );
    let rep = regions.report();
    let interior: usize = rep.iter().map(|r| r.mvc.interior_vertices).sum();
    let negative: usize = rep.iter().map(|r| r.mvc.negative_weight_vertices).sum();
    let outside: usize = rep.iter().map(|r| r.mvc.outside_projection).sum();
    let min_w = rep.iter().map(|r| r.mvc.min_weight).fold(f64::INFINITY, f64::min);
    eprintln!(
        "MVC: {interior} interior vertices, {negative} with a negative weight (smallest weight {min_w:+.3}), {outside} projecting outside their loop (3-D MVC)"
    );
    // Second protocol: first half of the clip → second half (contiguous folds: neighbouring
    // frames of a clip are nearly equal).
    let (a, b) = clip.split_at(60);
    let clip_params = TrainParams { fold_layout: FoldLayout::Blocks, ..Default::default() };
    let rig2 = animation::train(&rest, "ict", &regions, &markers, a, b, &clip_params).unwrap();
    let t2 = &rig2.training;
    let (seed2, ridge2, floor2) = (t2.seed_test.unwrap().relative, t2.ridge_test.unwrap().relative, t2.mvc_floor_test.unwrap().relative);
    eprintln!(
        "marker training (clip first half → second half): seed {:.2} %, ridge {:.2} % (λ_rel {:e}), MVC floor {:.2} %",
        100.0 * seed2,
        100.0 * ridge2,
        t2.ridge_lambda_rel,
        100.0 * floor2
    );
    assert!((12..=20).contains(&t.markers));
    // Measured with the bundled set (83 regions: the 18 anatomical ones split into parts of about
    // 100 vertices; 20 markers placed greedily on the training poses), see
    // crates/fr-core/examples/ict_regions.rs — 53 poses → clip: seed 7.30 %, ridge 13.44 %
    // (λ_rel 10^-1.5), MVC floor 7.30 %; first half → second half: seed 22.79 %, ridge 22.79 %,
    // floor 7.75 %. (Before, 18 regions and 19 landmark markers: seed 17.6 %, ridge 25.3 %, floor
    // 17.6 %; half → half 31.0 % both.) Region set, markers and λ were chosen on training data
    // only. Training is deterministic, so the bounds below are the measured figures plus 0.3
    // percentage points: room for floating-point differences between platforms (SVD, Cholesky,
    // summation order), not for a change of method or data; a regression fails them. The ridge
    // figure must also meet the aim of 15 %.
    let bound = |measured: f64| measured / 100.0 + 0.003;
    assert!(floor.relative <= bound(7.30), "MVC floor {:.2} %", 100.0 * floor.relative);
    assert!(seed.relative <= bound(7.30), "seed held-out error {:.2} %", 100.0 * seed.relative);
    assert!(ridge.relative <= bound(13.44) && ridge.relative <= 0.15, "ridge held-out error {:.2} %", 100.0 * ridge.relative);
    assert!(seed2 <= bound(22.79) && ridge2 <= bound(22.79) && floor2 <= bound(7.75), "half → half: seed {seed2}, ridge {ridge2}, floor {floor2}");
    // Rest pose reproduced exactly through the whole chain.
    let anim = animation::Animator::new(&rig, &rest, regions.clone()).unwrap();
    let z = anim.displacements(&[vec![DVec3::ZERO; markers.len()]], Method::Ridge);
    assert!(z[0].iter().all(|d| d.length() < 1e-9));
}

fn gt_transform(case: &Path) -> (f64, DMat3) {
    let gt: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(case.join("gt.json")).unwrap()).unwrap();
    let s = gt["transform"]["s"].as_f64().unwrap();
    let r = &gt["transform"]["R"];
    let m = |i: usize, j: usize| r[i][j].as_f64().unwrap();
    // Row-major R → glam's column-major.
    let rot = DMat3::from_cols(DVec3::new(m(0, 0), m(1, 0), m(2, 0)), DVec3::new(m(0, 1), m(1, 1), m(2, 1)), DVec3::new(m(0, 2), m(1, 2), m(2, 2)));
    (s, rot)
}

#[test]
fn retargeting_expression_blendshapes_onto_a_fitted_case() {
    let src_path = assets().join("ict_face/ict_face_neutral.obj");
    let source = io::read_mesh(&src_path, &io::Limits::default()).unwrap();
    let ms = io::read_glb_morph_targets(assets().join("ict_face/ict_face_expressions.glb"), &io::Limits::default()).unwrap();
    let case = assets().join("cases/ict_remesh_fullrot_expr/case_000");
    // Registered as `fr register` does by default: with the built-in prior.
    let reg =
        fr_tests::register_as(&src_path, &assets().join("ict_face/landmarks.json"), &case.join("target.obj"), None, fr_tests::Basis::Prior, Mode::Refined);
    let (s, rot) = gt_transform(&case);
    let gt: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(case.join("gt.json")).unwrap()).unwrap();
    let covered: Vec<usize> = gt["covered_source_vertices"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let measure = |params: &RetargetParams| -> (f64, f64) {
        let (out, _) = animation::retarget(&source, &reg.fitted, &ms.deltas, params).unwrap();
        let (mut e, mut d, mut per) = (0.0, 0.0, Vec::new());
        for (k, delta) in ms.deltas.iter().enumerate() {
            let (mut ek, mut dk) = (0.0, 0.0);
            for &i in &covered {
                let truth = s * (rot * delta[i]);
                ek += out[k][i].distance(truth);
                dk += truth.length();
            }
            e += ek;
            d += dk;
            if dk > 0.0 {
                per.push(ek / dk);
            }
        }
        (e / d, per.iter().sum::<f64>() / per.len() as f64)
    };
    let (jac, jac_per) = measure(&RetargetParams::default());
    let (none, none_per) = measure(&RetargetParams { scale: ScaleMode::None, ..Default::default() });
    let pose = reg.report.basis_fit.as_ref().expect("the built-in prior ran").target_from_source;
    let (prior, prior_per) = measure(&RetargetParams { scale: ScaleMode::Prior, prior_pose: Some(pose), ..Default::default() });
    eprintln!(
        "retargeting 53 blendshapes onto fr's fit of ict_remesh_fullrot_expr/case_000 (s = {s:.3}): error / delta magnitude: jacobian {:.2} % (per-blendshape mean {:.2} %), none {:.1} % (per-blendshape mean {:.1} %)",
        100.0 * jac,
        100.0 * jac_per,
        100.0 * none,
        100.0 * none_per
    );
    eprintln!("  prior-fit similarity {:.2} % (per-blendshape mean {:.2} %; scale {:.4})", 100.0 * prior, 100.0 * prior_per, pose.scale);
    assert!(jac <= 0.10 && jac_per <= 0.10, "jacobian retargeting error {:.2} % > 10 %", 100.0 * jac);
    assert!(jac < none);
    // The case is sampled from the ICT model, whose identity modes the prior spans: the prior
    // fit's similarity is the case's own up to the fit's error, which was 0.3 % (scale 1.080
    // against 1.078). 2 % allows a fit a few times worse, and still fails a Jacobian-like map.
    assert!(prior <= 0.02 && prior_per <= 0.02, "prior-scaled retargeting error {:.2} % > 2 %", 100.0 * prior);
    assert!(prior < jac);
}
