//! `fr register`'s quality outputs on a noisy single-view scan (the bundled `ict_scan_expr`
//! case): quality.json (provenance and confidence per source vertex), the headline that can fail
//! (printed and in report.json's `summary`), and the GLB's `_FR_CONFIDENCE` / `_FR_PROVENANCE`
//! attributes (and `COLOR_0` only with --confidence-colors) under the Khronos validator.

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// The JSON chunk of a GLB.
fn glb_json(p: &Path) -> Value {
    let b = std::fs::read(p).unwrap();
    let len = u32::from_le_bytes([b[12], b[13], b[14], b[15]]) as usize;
    serde_json::from_slice(&b[20..20 + len]).unwrap()
}

/// The number after `key` in `line` (up to the next space).
fn number_after(line: &str, key: &str) -> f64 {
    let i = line.find(key).unwrap_or_else(|| panic!("no `{key}` in {line}")) + key.len();
    line[i..].split_whitespace().next().unwrap().trim_end_matches([',', ';']).parse().unwrap()
}

#[test]
fn a_noisy_scan_gets_a_headline_that_is_not_zero_and_quality_per_vertex() {
    let d = scratch("quality");
    let (src, lm) = ict();
    let tgt = assets().join("cases/ict_scan_expr/case_000/target.obj");
    let out = d.join("out");
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out), "--confidence-colors"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr);
    let line = stderr.lines().find(|l| l.starts_with("fr: registered")).expect("the one-line summary");

    let q = read_json(&out.join("quality.json"));
    let report = read_json(&out.join("report.json"));
    let n = 9409;
    let prov = q["vertices"]["provenance"].as_array().unwrap();
    let conf = q["vertices"]["confidence"].as_array().unwrap();
    assert_eq!((prov.len(), conf.len()), (n, n));
    assert!(prov.iter().all(|p| ["fitted", "filled", "rejected"].contains(&p.as_str().unwrap())));
    assert!(conf.iter().all(|c| (0.0..=1.0).contains(&c.as_f64().unwrap())));
    // A single-view scan covers only part of the ICT face (which goes round to the ears).
    let filled = prov.iter().filter(|p| *p == "filled").count();
    assert!(filled > n / 20 && filled < n / 2, "{filled} filled");

    // The headline: the report's summary is quality.json's, and the line prints it.
    let summary = &report["summary"];
    assert_eq!(summary, &q["summary"]);
    let before = summary["surface_error_before_projection"]["median"].as_f64().unwrap();
    assert!(before > 0.0, "the error before the final projection is not zero on a noisy scan");
    let printed = number_after(line, "before the final projection median ");
    assert_eq!(format!("{printed:.4}"), format!("{:.4}", 100.0 * before), "{line}");
    assert!(printed > 0.0, "{line}");
    let after = summary["surface_error_after_projection"]["median"].as_f64().unwrap();
    assert_eq!(format!("{:.4}", number_after(line, "after it ")), format!("{:.4}", 100.0 * after), "{line}");
    let share = |k: &str| summary[k].as_f64().unwrap();
    assert!((share("fitted_share") + share("filled_share") + share("rejected_share") - 1.0).abs() < 1e-9);
    assert_eq!(format!("{:.1}", number_after(line, "filled ")), format!("{:.1}", 100.0 * share("filled_share")), "{line}");
    let worst = &summary["worst_landmark"];
    assert!(line.contains(&format!("worst landmark {} confidence {:.2}", worst["name"].as_str().unwrap(), worst["confidence"].as_f64().unwrap())), "{line}");
    assert_eq!(summary["warnings"], report["registration"]["warnings"]);
    let warnings = summary["warnings"].as_array().unwrap();
    assert!(!warnings.is_empty(), "a single-view scan of part of the face warns");
    assert!(warnings.iter().any(|w| w.as_str().unwrap().contains("of the face was filled")), "{warnings:?}");
    for w in warnings {
        assert!(stderr.lines().any(|l| l == format!("warning: {}", w.as_str().unwrap())), "{stderr}");
    }
    let count = if warnings.len() == 1 { "1 warning".to_string() } else { format!("{} warnings", warnings.len()) };
    assert!(line.contains(&format!("; {count};")), "{line}");
    // The report lists quality.json among the outputs, and the folder reads back with it.
    assert!(report["outputs"].as_array().unwrap().iter().any(|o| o == "quality.json"), "{}", report["outputs"]);

    // The GLB carries the attributes and passes the validator.
    let glb = out.join("registered.glb");
    let j = glb_json(&glb);
    let attrs = &j["meshes"][0]["primitives"][0]["attributes"];
    for a in ["_FR_CONFIDENCE", "_FR_PROVENANCE", "COLOR_0"] {
        assert!(attrs[a].is_u64(), "{a} missing: {attrs}");
    }
    assert_eq!(j["accessors"][attrs["_FR_PROVENANCE"].as_u64().unwrap() as usize]["componentType"], 5121);
    validate_gltf(&glb);

    // Without the flag: no COLOR_0, the same quality attributes.
    let out2 = d.join("plain");
    let o = fr(&["register", "--quiet", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out2)]);
    assert!(o.status.success());
    let attrs = glb_json(&out2.join("registered.glb"))["meshes"][0]["primitives"][0]["attributes"].clone();
    assert!(attrs["COLOR_0"].is_null() && attrs["_FR_CONFIDENCE"].is_u64() && attrs["_FR_PROVENANCE"].is_u64(), "{attrs}");
    validate_gltf(&out2.join("registered.glb"));
    assert_eq!(std::fs::read(out.join("quality.json")).unwrap(), std::fs::read(out2.join("quality.json")).unwrap(), "quality.json is deterministic");
}
