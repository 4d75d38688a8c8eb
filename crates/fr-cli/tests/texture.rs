//! End-to-end tests of texture transfer in the `fr` binary: `fr register --texture`, `fr texture`,
//! and their bad inputs (missing / corrupt / oversized texture image, target without UVs), each
//! giving exit code 2 and one line naming the file — or, with `--allow-missing-texture`, a
//! warning, a report entry and untextured outputs.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Output;

use fr_core::io;
use fr_core::texture::RgbaImage;

fn case() -> PathBuf {
    assets().join("cases/ict_remesh_clean/case_001")
}

fn report(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// A copy of the case's target in `d` (OBJ + MTL), with `png` as its texture bytes (none: no PNG).
fn target_copy(d: &Path, png: Option<&[u8]>) -> PathBuf {
    std::fs::copy(case().join("target.obj"), d.join("target.obj")).unwrap();
    std::fs::copy(case().join("target.mtl"), d.join("target.mtl")).unwrap();
    if let Some(b) = png {
        std::fs::write(d.join("target.png"), b).unwrap();
    }
    d.join("target.obj")
}

fn expect_bad(o: &Output, must_mention: &[&str]) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "exit code: stderr {err}");
    assert!(!err.contains("panicked"), "panic: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line expected: {err}");
    for m in must_mention {
        assert!(err.to_lowercase().contains(&m.to_lowercase()), "{err:?} should mention {m:?}");
    }
    eprintln!("{}", err.trim_end());
    err
}

#[test]
fn register_with_texture_then_texture_alone() {
    let d = scratch("ok");
    let out = d.join("reg");
    let (src, lm) = ict();
    let tgt = case().join("target.obj");
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out), "--texture", "--texture-size", "512", "--quiet"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["registered.obj", "registered.mtl", "registered.glb", "landmarks_target.json", "report.json", "texture.png", "texture_coverage.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let obj = std::fs::read_to_string(out.join("registered.obj")).unwrap();
    assert!(obj.contains("mtllib registered.mtl") && obj.contains("usemtl"), "OBJ does not use the MTL");
    assert!(std::fs::read_to_string(out.join("registered.mtl")).unwrap().contains("map_Kd texture.png"));
    // Both meshes read back with the source's UVs and the texture.
    let m = io::read_mesh_default(out.join("registered.obj")).unwrap();
    assert_eq!(m.texture, Some(fr_core::TextureRef::File(out.join("texture.png"))));
    let src_mesh = io::read_mesh_default(&src).unwrap();
    assert_eq!(m.uv.as_ref().unwrap().triangles, src_mesh.uv.as_ref().unwrap().triangles);
    let g = io::read_mesh_default(out.join("registered.glb")).unwrap();
    let img = io::load_texture_default(g.texture.as_ref().expect("GLB texture")).unwrap();
    assert_eq!((img.width(), img.height()), (512, 512));
    validate_gltf(&out.join("registered.glb"));
    // Report: every registration field still there, plus the texture section.
    let r = report(&out.join("report.json"));
    for k in
        ["tool", "command", "arguments", "inputs", "outputs", "threads", "total_seconds", "read_seconds", "register_seconds", "write_seconds", "registration"]
    {
        assert!(r.get(k).is_some(), "report lacks {k}");
    }
    let t = &r["texture"];
    assert_eq!(t["status"], "textured");
    assert!(t["texel_hit_rate"].as_f64().unwrap() > 0.95, "{t}");
    assert!(t["vertex_hit_rate"].as_f64().unwrap() > 0.95);
    assert!(t["texels_covered"].as_u64().unwrap() > 100_000);
    assert!(t["synthesis"]["total_seconds"].as_f64().is_some());
    assert!(r["outputs"].as_array().unwrap().iter().any(|v| v == "texture.png"));

    // `fr texture` on the registration folder, into another folder.
    let out2 = d.join("tex");
    let o = fr(&["texture", "--registered", s(&out), "--tgt", s(&tgt), "--out", s(&out2), "--size", "256", "--padding", "4", "--quiet"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["registered.obj", "registered.mtl", "registered.glb", "report.json", "texture.png", "texture_coverage.png"] {
        assert!(out2.join(f).is_file(), "{f} missing");
    }
    let r = report(&out2.join("report.json"));
    assert_eq!(r["command"], "texture");
    assert_eq!(r["texture"]["synthesis"]["width"], 256);
    assert_eq!(r["texture"]["synthesis"]["padding"], 4);
    assert!(r["texture"]["texel_hit_rate"].as_f64().unwrap() > 0.95);
    // Writing into the registration folder would overwrite its registered.obj: refused.
    let o = fr(&["texture", "--registered", s(&out), "--tgt", s(&tgt), "--out", s(&out)]);
    expect_bad(&o, &["would overwrite"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn missing_texture_is_an_error_or_skipped_when_allowed() {
    let d = scratch("missing");
    let tgt = target_copy(&d, None);
    let (src, lm) = ict();
    // fr register --texture: fails before registering, nothing written.
    let out = d.join("reg");
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out), "--texture"]);
    expect_bad(&o, &["target.png"]);
    assert!(!out.exists(), "nothing may be written on failure");
    // fr texture likewise.
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&out)]);
    expect_bad(&o, &["target.png"]);
    assert!(!out.exists());
    // Allowed: a warning line, untextured outputs, the reason in the report.
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&out), "--allow-missing-texture"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "{err}");
    assert!(err.contains("warning") && err.contains("target.png"), "{err}");
    assert!(out.join("registered.obj").is_file() && out.join("registered.glb").is_file());
    assert!(!out.join("texture.png").exists());
    let r = report(&out.join("report.json"));
    assert_eq!(r["texture"]["status"], "skipped");
    assert!(r["texture"]["reason"].as_str().unwrap().contains("target.png"));
    // A target whose MTL names no texture at all.
    std::fs::write(d.join("target.mtl"), "newmtl scan\nKd 1 1 1\n").unwrap();
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&d.join("o2"))]);
    expect_bad(&o, &["target.obj", "no texture image"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn corrupt_texture_is_an_error_naming_the_file() {
    let d = scratch("corrupt");
    let tgt = target_copy(&d, Some(b"\x89PNG\r\n\x1a\nthis is not a png at all"));
    let (src, lm) = ict();
    let out = d.join("out");
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&out)]);
    expect_bad(&o, &["target.png"]);
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out), "--texture"]);
    expect_bad(&o, &["target.png"]);
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&d);
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

#[test]
fn oversized_texture_is_refused_without_allocating() {
    let d = scratch("huge");
    // A valid small PNG whose header then claims 100 000 × 100 000 pixels (CRC fixed).
    io::save_png(d.join("small.png"), &RgbaImage::new(2, 2)).unwrap();
    let mut png = std::fs::read(d.join("small.png")).unwrap();
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let crc = crc32(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    let tgt = target_copy(&d, Some(&png));
    let (src, _) = ict();
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&d.join("out"))]);
    expect_bad(&o, &["target.png", "above the limit"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn target_without_uvs_is_an_error() {
    let d = scratch("nouv");
    let text = std::fs::read_to_string(case().join("target.obj")).unwrap();
    let mut plain = String::new();
    for l in text.lines() {
        if l.starts_with("vt ") || l.starts_with("mtllib") || l.starts_with("usemtl") {
            continue;
        }
        if let Some(rest) = l.strip_prefix("f ") {
            let idx: Vec<&str> = rest.split_whitespace().map(|c| c.split('/').next().unwrap()).collect();
            plain.push_str(&format!("f {}\n", idx.join(" ")));
        } else {
            plain.push_str(l);
            plain.push('\n');
        }
    }
    let tgt = d.join("scan.obj");
    std::fs::write(&tgt, plain).unwrap();
    let (src, lm) = ict();
    let out = d.join("out");
    let o = fr(&["texture", "--registered", s(&src), "--tgt", s(&tgt), "--out", s(&out)]);
    expect_bad(&o, &["scan.obj", "texture coordinates"]);
    // Even with --allow-missing-texture: the UVs are not the image.
    let o = fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&tgt), "--out", s(&out), "--texture", "--allow-missing-texture"]);
    expect_bad(&o, &["scan.obj", "texture coordinates"]);
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn texture_options_need_texture() {
    let (src, lm) = ict();
    let o =
        fr(&["register", "--src", s(&src), "--src-landmarks", s(&lm), "--tgt", s(&case().join("target.obj")), "--out", "/tmp/never", "--texture-size", "512"]);
    assert_eq!(o.status.code(), Some(2));
    let help = String::from_utf8_lossy(&fr(&["texture", "--help"]).stdout).to_string();
    for opt in ["--registered", "--tgt", "--out", "--size", "--padding", "--allow-missing-texture", "--fallback-texture"] {
        assert!(help.contains(opt), "help lacks {opt}");
    }
}
