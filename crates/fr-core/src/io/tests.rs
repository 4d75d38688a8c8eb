use std::path::{Path, PathBuf};

use glam::{DVec2, DVec3};

use super::*;
use crate::landmarks::{SourceLandmark, TargetLandmark};
use crate::mesh::UvChannel;

/// A fresh directory for one test.
fn tmp_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fr-io-tests-{}", std::process::id())).join(test);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A file of the shared data folder (beside the checkout).
/// A file of the shared data set, from the repository's own copy in `assets/`: meshes at the same
/// relative paths, landmark files in their original (shared) formats under `assets/shared_formats/`.
fn data(rel: &str) -> PathBuf {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets");
    match rel {
        "ict_face/landmarks_ibug68.json" => assets.join("shared_formats/ict_landmarks_ibug68.json"),
        "cases/ict_remesh_clean/case_000/source_landmarks.json" => assets.join("shared_formats/case_000_source_landmarks.json"),
        "cases/ict_remesh_clean/case_000/target_landmarks.json" => assets.join("shared_formats/case_000_target_landmarks.json"),
        "lee_perry_smith/landmarks_approx.json" => assets.join("shared_formats/lee_landmarks_approx.json"),
        _ => assets.join(rel),
    }
}

/// A unit square in two triangles with a UV seam along its diagonal (vertices 0 and 2 have
/// two texture coordinates each). All values are exact in f32.
fn seam_square() -> Mesh {
    Mesh {
        positions: vec![DVec3::new(0.0, 0.0, 0.0), DVec3::new(1.0, 0.0, 0.0), DVec3::new(1.0, 1.0, 0.25), DVec3::new(0.0, 1.0, 0.5)],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
        uv: Some(UvChannel {
            coords: vec![DVec2::new(0.0, 0.0), DVec2::new(0.5, 0.0), DVec2::new(0.5, 0.5), DVec2::new(0.5, 0.25), DVec2::new(1.0, 0.75), DVec2::new(0.5, 1.0)],
            triangles: vec![[0, 1, 2], [3, 4, 5]],
        }),
        texture: None,
    }
}

/// A valid 2×2 PNG.
fn small_png() -> Vec<u8> {
    let img = image::RgbaImage::from_fn(2, 2, |x, y| image::Rgba([(x * 255) as u8, (y * 255) as u8, 128, 255]));
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png).unwrap();
    buf
}

fn err_text<T: std::fmt::Debug>(r: Result<T>) -> String {
    r.expect_err("expected an error").to_string()
}

fn assert_names_file(r: Result<Mesh>, file: &Path) -> String {
    let e = err_text(r);
    let name = file.file_name().unwrap().to_string_lossy().into_owned();
    assert!(e.contains(&name), "error does not name {name}: {e}");
    e
}

// ------------------------------------------------------------------------------------------
// Round trips

#[test]
fn obj_round_trip_keeps_positions_triangles_and_uv_indices() {
    let d = tmp_dir("obj_round_trip");
    let mut m = seam_square();
    m.positions[1] = DVec3::new(0.1, 1.0 / 3.0, -2e-7); // not exact in f32: must survive exactly
    let p = d.join("square.obj");
    let mat = ObjMaterial { name: "skin".into(), texture_file: Some("square.png".into()) };
    write_obj(&p, &m, Some(&mat)).unwrap();
    assert!(d.join("square.mtl").is_file());
    let r = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(r.positions, m.positions);
    assert_eq!(r.triangles, m.triangles);
    assert_eq!(r.uv, m.uv);
    assert_eq!(r.texture, Some(TextureRef::File(d.join("square.png"))));

    // Without material and UVs: no texture, no UVs.
    let plain = Mesh::new(m.positions.clone(), m.triangles.clone());
    write_obj(d.join("plain.obj"), &plain, None).unwrap();
    let r = read_mesh(d.join("plain.obj"), &Limits::default()).unwrap();
    assert_eq!(r, plain);
}

#[test]
fn obj_reader_handles_polygons_negative_indices_groups_and_missing_mtl() {
    let d = tmp_dir("obj_features");
    let p = d.join("quad.OBJ"); // extension is case-insensitive
    std::fs::write(
        &p,
        "mtllib missing.mtl\no a\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 1.0 0.5 0.5\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
         vn 0 0 1\ng g1\nusemtl none\nf -4/1/1 -3/2/1 -2/3/1 -1/4/1\nl 1 2\no b\nv 2 0 0 \\\n  # continued\nf 2/2 5/1 3/3\n",
    )
    .unwrap();
    let m = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(m.positions.len(), 5);
    assert_eq!(m.positions[4], DVec3::new(2.0, 0.0, 0.0));
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [1, 4, 2]]);
    let uv = m.uv.unwrap();
    assert_eq!(uv.triangles, vec![[0, 1, 2], [0, 2, 3], [1, 0, 2]]);
    assert_eq!(m.texture, None);

    // Some faces without UVs: UVs dropped.
    std::fs::write(d.join("mixed.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 3 2\n").unwrap();
    let m = read_mesh(d.join("mixed.obj"), &Limits::default()).unwrap();
    assert!(m.uv.is_none());
    assert_eq!(m.triangles.len(), 2);
}

#[test]
fn glb_round_trip_keeps_positions_triangles_uvs_and_texture() {
    let d = tmp_dir("glb_round_trip");
    let m = seam_square();
    let png = small_png();
    let p = d.join("square.glb");
    write_glb(&p, &m, &GlbOptions { texture_png: Some(png.clone()), ..Default::default() }).unwrap();
    let r = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(r.positions, m.positions);
    assert_eq!(r.triangles, m.triangles);
    assert_eq!(r.uv, m.uv);
    assert_eq!(r.texture, Some(TextureRef::Embedded { mime: "image/png".into(), bytes: png }));
    let img = load_texture(r.texture.as_ref().unwrap(), &Limits::default()).unwrap();
    assert_eq!(img.dimensions(), (2, 2));

    // Without UVs.
    let plain = Mesh::new(m.positions.clone(), m.triangles.clone());
    write_glb(d.join("plain.glb"), &plain, &GlbOptions::default()).unwrap();
    assert_eq!(read_mesh(d.join("plain.glb"), &Limits::default()).unwrap(), plain);

    // A texture without UVs is refused.
    let e = err_text(write_glb(d.join("bad.glb"), &plain, &GlbOptions { texture_png: Some(small_png()), ..Default::default() }));
    assert!(e.contains("bad.glb") && e.contains("UVs"), "{e}");
    assert!(!d.join("bad.glb").exists());
}

#[test]
fn glb_morph_targets_and_animation_round_trip() {
    let d = tmp_dir("glb_morph");
    let m = seam_square();
    let t0 = vec![DVec3::new(0.5, 0.0, 0.0), DVec3::ZERO, DVec3::new(0.0, -0.25, 1.0), DVec3::new(0.0, 0.0, 2.0)];
    let t1 = vec![DVec3::ZERO, DVec3::new(0.0, 0.125, 0.0), DVec3::ZERO, DVec3::new(-1.0, 0.0, 0.0)];
    let anim = MorphAnimation { name: "wave".into(), times: vec![0.0, 0.5, 1.0], weights: vec![vec![0.0, 0.0], vec![0.5, 0.25], vec![1.0, 0.0]] };
    let opts = GlbOptions {
        texture_png: Some(small_png()),
        morph_targets: vec![("jawOpen".into(), t0.clone()), ("smile".into(), t1.clone())],
        animation: Some(anim.clone()),
        name: Some("square".into()),
        quality: None,
    };
    let p = d.join("morph.glb");
    write_glb(&p, &m, &opts).unwrap();
    let set = read_glb_morph_targets(&p, &Limits::default()).unwrap();
    assert_eq!(set.names, vec!["jawOpen".to_string(), "smile".to_string()]);
    assert_eq!(set.deltas, vec![t0, t1]);
    assert_eq!(set.animation, Some(anim));
    assert_eq!(read_mesh(&p, &Limits::default()).unwrap().positions, m.positions);

    // Wrong delta count and bad animations are refused before writing.
    let mut bad = opts.clone();
    bad.morph_targets[1].1.pop();
    assert!(err_text(write_glb(&p, &m, &bad)).contains("smile"));
    let mut bad = opts.clone();
    bad.animation.as_mut().unwrap().times[2] = 0.5;
    assert!(err_text(write_glb(&p, &m, &bad)).contains("increase"));
    // A file without targets says so.
    write_glb(d.join("plain.glb"), &m, &GlbOptions::default()).unwrap();
    assert!(err_text(read_glb_morph_targets(d.join("plain.glb"), &Limits::default())).contains("no morph targets"));
}

#[test]
fn gltf_reader_applies_node_transforms_and_welds_without_extras() {
    // A hand-written .gltf: two triangles sharing an edge, the shared vertices duplicated
    // (no extras), under a node translated by (10, 0, 0) and scaled by -1 in x (mirror).
    let d = tmp_dir("gltf_nodes");
    let pos: [f32; 18] = [0., 0., 0., 1., 0., 0., 0., 1., 0., 1., 0., 0., 1., 1., 0., 0., 1., 0.];
    let bytes: Vec<u8> = pos.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(d.join("buf.bin"), &bytes).unwrap();
    let gltf = serde_json::json!({
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "buf.bin", "byteLength": 72}],
        "bufferViews": [{"buffer": 0, "byteLength": 72}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 6, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"children": [1], "translation": [10, 0, 0]}, {"mesh": 0, "scale": [-1, 1, 1]}],
        "scenes": [{"nodes": [0]}],
        "scene": 0
    });
    let p = d.join("mirror.gltf");
    std::fs::write(&p, serde_json::to_vec(&gltf).unwrap()).unwrap();
    let m = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(m.positions, vec![DVec3::new(10., 0., 0.), DVec3::new(9., 0., 0.), DVec3::new(10., 1., 0.), DVec3::new(9., 1., 0.)]);
    // Mirrored: winding flipped so normals keep pointing the same way as the mirrored surface.
    assert_eq!(m.triangles, vec![[0, 2, 1], [1, 2, 3]]);
}

#[test]
fn ply_ascii_with_uvs_and_polygons() {
    let d = tmp_dir("ply_ascii");
    let p = d.join("quad.ply");
    std::fs::write(
        &p,
        "ply\nformat ascii 1.0\ncomment hand-made\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
         property float s\nproperty float t\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0 0 0\n1 0 0 1 0\n1 1 0 1 1\n0 1 0.5 0 1\n4 0 1 2 3\n",
    )
    .unwrap();
    let m = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(m.positions[3], DVec3::new(0.0, 1.0, 0.5));
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    let uv = m.uv.unwrap();
    assert_eq!(uv.coords[2], DVec2::new(1.0, 1.0));
    assert_eq!(uv.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

/// A binary PLY: double x y z + an ignored uchar, a uint face list, an extra `edge` element.
fn binary_ply(big_endian: bool, vertex_count_in_header: u64, truncate_body: usize) -> Vec<u8> {
    let fmt = if big_endian { "binary_big_endian" } else { "binary_little_endian" };
    let mut b = format!(
        "ply\nformat {fmt} 1.0\nelement vertex {vertex_count_in_header}\nproperty double x\nproperty double y\nproperty double z\n\
         property uchar red\nelement face 2\nproperty list uchar uint vertex_indices\nelement edge 1\nproperty int vertex1\n\
         property int vertex2\nend_header\n"
    )
    .into_bytes();
    let f64b = |x: f64| if big_endian { x.to_be_bytes() } else { x.to_le_bytes() };
    let u32b = |x: u32| if big_endian { x.to_be_bytes() } else { x.to_le_bytes() };
    let mut body = Vec::new();
    for p in [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.1], [0.0, 1.0, 0.0]] {
        for x in p {
            body.extend_from_slice(&f64b(x));
        }
        body.push(200);
    }
    for f in [[0u32, 1, 2], [0, 2, 3]] {
        body.push(3);
        for i in f {
            body.extend_from_slice(&u32b(i));
        }
    }
    body.extend_from_slice(&u32b(0));
    body.extend_from_slice(&u32b(1));
    body.truncate(body.len() - truncate_body);
    b.extend_from_slice(&body);
    b
}

#[test]
fn ply_binary_little_and_big_endian() {
    let d = tmp_dir("ply_binary");
    for be in [false, true] {
        let p = d.join(format!("quad_{be}.ply"));
        std::fs::write(&p, binary_ply(be, 4, 0)).unwrap();
        let m = read_mesh(&p, &Limits::default()).unwrap();
        assert_eq!(m.positions.len(), 4);
        assert_eq!(m.positions[2], DVec3::new(1.0, 1.0, 0.1));
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(m.uv.is_none());
    }
}

// ------------------------------------------------------------------------------------------
// The shared data

/// Positions used with more than one UV index (the ICT OBJ's seam vertices: their duplicated
/// `vt` entries hold identical values, so this counts indices, not values).
fn seam_vertices(m: &Mesh) -> usize {
    let uv = m.uv.as_ref().unwrap();
    let mut uvs_of: Vec<Vec<u32>> = vec![Vec::new(); m.positions.len()];
    for (t, u) in m.triangles.iter().zip(&uv.triangles) {
        for k in 0..3 {
            let l = &mut uvs_of[t[k] as usize];
            if !l.contains(&u[k]) {
                l.push(u[k]);
            }
        }
    }
    uvs_of.iter().filter(|l| l.len() > 1).count()
}

#[test]
fn ict_obj_counts_and_seams() {
    let m = read_mesh(data("ict_face/ict_face_neutral.obj"), &Limits::default()).unwrap();
    assert_eq!(m.positions.len(), 9409);
    assert_eq!(m.triangles.len(), 18460);
    assert_eq!(m.uv.as_ref().unwrap().coords.len(), 9547);
    assert_eq!(seam_vertices(&m), 138);
    assert!(m.texture.is_none());
}

#[test]
fn ict_glb_welds_to_obj_vertices_with_targets_and_animation() {
    let glb = data("ict_face/ict_face_expressions.glb");
    let m = read_mesh(&glb, &Limits::default()).unwrap();
    let obj = read_mesh(data("ict_face/ict_face_neutral.obj"), &Limits::default()).unwrap();
    assert_eq!(m.positions.len(), 9409);
    assert_eq!(m.triangles.len(), 18460);
    // Welded by original_vertex_index: the OBJ's vertex order, to f32 precision.
    let worst = m.positions.iter().zip(&obj.positions).map(|(a, b)| (*a - *b).abs().max_element()).fold(0.0, f64::max);
    assert!(worst < 1e-5, "GLB vs OBJ positions differ by {worst}");
    assert_eq!(m.triangles, obj.triangles);
    assert_eq!(seam_vertices(&m), 138);
    assert!(matches!(&m.texture, Some(TextureRef::Embedded { mime, .. }) if mime == "image/png"));
    load_texture(m.texture.as_ref().unwrap(), &Limits::default()).unwrap();

    let set = read_glb_morph_targets(&glb, &Limits::default()).unwrap();
    assert_eq!(set.names.len(), 53);
    assert_eq!(set.deltas.len(), 53);
    assert!(set.deltas.iter().all(|d| d.len() == 9409));
    assert!(set.deltas.iter().all(|d| d.iter().any(|v| v.length() > 0.0)));
    let a = set.animation.unwrap();
    assert_eq!(a.name, "blink_smile_talk");
    assert_eq!(a.times.len(), 121);
    assert_eq!(a.weights.len(), 121);
    assert!(a.weights.iter().all(|w| w.len() == 53));
}

#[test]
fn lee_obj_and_case_targets_with_textures() {
    let m = read_mesh(data("lee_perry_smith/lee_perry_smith.obj"), &Limits::default()).unwrap();
    assert_eq!(m.positions.len(), 8838);
    assert_eq!(m.triangles.len(), 17672);
    assert_eq!(m.uv.as_ref().unwrap().coords.len(), 9218);
    let Some(TextureRef::File(tex)) = &m.texture else { panic!("no texture: {:?}", m.texture) };
    assert!(tex.is_file(), "{}", tex.display());
    assert!(tex.ends_with("lee_perry_smith_color.png"));
    let img = load_texture(m.texture.as_ref().unwrap(), &Limits::default()).unwrap();
    assert_eq!(img.dimensions(), (1024, 1024));

    for case in ["ict_remesh_clean/case_000", "ict_remesh_fullrot_expr/case_000", "ict_scan_expr/case_000"] {
        let m = read_mesh(data(&format!("cases/{case}/target.obj")), &Limits::default()).unwrap();
        assert!(m.uv.is_some(), "{case}");
        let Some(TextureRef::File(tex)) = &m.texture else { panic!("{case}: no texture") };
        assert!(tex.is_file(), "{}", tex.display());
    }
}

#[test]
fn shared_landmark_files_read_in_both_formats() {
    let ict = read_source_landmarks(data("ict_face/landmarks_ibug68.json")).unwrap();
    assert_eq!(ict.len(), 68);
    assert_eq!(ict[0], SourceLandmark { name: "ibug_00".into(), vertex: 1225 });
    assert_eq!(ict[36].name, "ibug_36");
    let src = read_source_landmarks(data("cases/ict_remesh_clean/case_000/source_landmarks.json")).unwrap();
    assert_eq!(src, ict);
    let tgt = read_target_landmarks(data("cases/ict_remesh_clean/case_000/target_landmarks.json")).unwrap();
    assert_eq!(tgt.len(), 68);
    assert_eq!(tgt[8].name, "ibug_08");
    let lee = read_target_landmarks(data("lee_perry_smith/landmarks_approx.json")).unwrap();
    assert_eq!(lee.len(), 14);
    assert_eq!(lee[0].name, "ibug_08");
    assert_eq!(lee[0].position, [-0.085, -0.5, 2.0429]);
    assert_eq!(lee[13].name, "ibug_66");
}

/// Writes GLBs for the Khronos validator (`node scripts/validate_gltf.mjs <files>`): the ICT
/// face with its 53 targets, animation, a texture and the quality attributes (`_FR_CONFIDENCE`,
/// `_FR_PROVENANCE`, `COLOR_0`), and the small square. Kept in
/// `$TMPDIR/fr-io-validator/`.
#[test]
fn write_sample_glbs_for_the_validator() {
    let d = std::env::temp_dir().join("fr-io-validator");
    std::fs::create_dir_all(&d).unwrap();
    let obj = read_mesh(data("ict_face/ict_face_neutral.obj"), &Limits::default()).unwrap();
    let set = read_glb_morph_targets(data("ict_face/ict_face_expressions.glb"), &Limits::default()).unwrap();
    let png = small_png();
    let opts = GlbOptions {
        texture_png: Some(png),
        morph_targets: set.names.iter().cloned().zip(set.deltas.iter().cloned()).collect(),
        animation: set.animation.clone(),
        name: Some("ict_face".into()),
        quality: Some(GlbQuality {
            confidence: (0..obj.positions.len()).map(|i| (i % 101) as f32 / 100.0).collect(),
            provenance: (0..obj.positions.len()).map(|i| (i % 3) as u8).collect(),
            colors: true,
        }),
    };
    let p = d.join("ict_sample.glb");
    write_glb(&p, &obj, &opts).unwrap();
    let back = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(back.positions.len(), 9409);
    assert_eq!(back.triangles, obj.triangles);
    assert_eq!(back.uv.as_ref().unwrap().triangles, obj.uv.as_ref().unwrap().triangles);
    let set2 = read_glb_morph_targets(&p, &Limits::default()).unwrap();
    assert_eq!(set2.names, set.names);
    let worst = set2.deltas.iter().flatten().zip(set.deltas.iter().flatten()).map(|(a, b)| (*a - *b).abs().max_element()).fold(0.0, f64::max);
    assert!(worst < 1e-6, "{worst}");

    let m = seam_square();
    let opts = GlbOptions {
        texture_png: Some(small_png()),
        morph_targets: vec![("a".into(), vec![DVec3::X; 4])],
        animation: Some(MorphAnimation { name: "a".into(), times: vec![0.0, 1.0], weights: vec![vec![0.0], vec![1.0]] }),
        name: None,
        quality: None,
    };
    write_glb(d.join("square_sample.glb"), &m, &opts).unwrap();
}

// ------------------------------------------------------------------------------------------
// Bad input: always an error naming the file, never a panic.

#[test]
fn missing_file_and_unknown_extension() {
    let d = tmp_dir("missing");
    for name in ["nope.obj", "nope.ply", "nope.glb", "nope.gltf"] {
        assert_names_file(read_mesh(d.join(name), &Limits::default()), &d.join(name));
    }
    std::fs::write(d.join("mesh.stl"), "solid").unwrap();
    let e = assert_names_file(read_mesh(d.join("mesh.stl"), &Limits::default()), &d.join("mesh.stl"));
    assert!(e.contains(".stl"), "{e}");
    let e = assert_names_file(read_mesh(d.join("mesh"), &Limits::default()), &d.join("mesh"));
    assert!(e.contains("extension"), "{e}");
    assert!(err_text(read_source_landmarks(d.join("lm.json"))).contains("lm.json"));
    assert!(err_text(load_texture(&TextureRef::File(d.join("t.png")), &Limits::default())).contains("t.png"));
}

#[test]
fn bad_obj_files() {
    let d = tmp_dir("bad_obj");
    let cases: &[(&str, &str, &str)] = &[
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "line 4"),
        ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
        ("vtrange.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n", "texture coordinate"),
        ("empty.obj", "", "no vertices"),
        ("comments.obj", "# nothing\n\n", "no vertices"),
        ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("short.obj", "v 0 0\n", "coordinates"),
        ("word.obj", "v 0 zero 0\n", "zero"),
        ("twocorner.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n", "corners"),
        ("flat.obj", "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "coincide"),
        ("binary.obj", "\u{0}\u{1}\u{2}\u{ff}garbage\n", "no vertices"),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = assert_names_file(read_mesh(&p, &Limits::default()), &p);
        assert!(e.contains(needle), "{name}: {e}");
    }
    // Limits.
    let p = d.join("many.obj");
    std::fs::write(&p, "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n").unwrap();
    let lim = Limits { max_vertices: 3, ..Limits::default() };
    assert!(matches!(read_mesh(&p, &lim), Err(Error::LimitExceeded { .. })));
    let lim = Limits { max_triangles: 1, ..Limits::default() };
    assert!(matches!(read_mesh(&p, &lim), Err(Error::LimitExceeded { .. })));
    let lim = Limits { max_file_bytes: 10, ..Limits::default() };
    assert!(err_text(read_mesh(&p, &lim)).contains("many.obj"));
    // A broken MTL is not an error; a short `Ka` line (which panics tobj) is harmless.
    std::fs::write(d.join("m.mtl"), "newmtl a\nKa 1 1\nmap_Kd -s 1 1 1 -clamp on tex file.png\n").unwrap();
    std::fs::write(d.join("withmtl.obj"), "mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let m = read_mesh(d.join("withmtl.obj"), &Limits::default()).unwrap();
    assert_eq!(m.texture, Some(TextureRef::File(d.join("tex file.png"))));
}

#[test]
fn bad_ply_files() {
    let d = tmp_dir("bad_ply");
    // A header claiming 10^12 vertices fails at once, before any allocation.
    let p = d.join("huge.ply");
    std::fs::write(&p, binary_ply(false, 1_000_000_000_000, 0)).unwrap();
    let t = std::time::Instant::now();
    let r = read_mesh(&p, &Limits::default());
    assert!(matches!(r, Err(Error::LimitExceeded { found: 1_000_000_000_000, .. })), "{r:?}");
    assert!(t.elapsed().as_secs_f64() < 1.0);
    // Within the limit but more than the file can hold.
    let p = d.join("claims.ply");
    std::fs::write(&p, binary_ply(false, 40_000_000, 0)).unwrap();
    let e = assert_names_file(read_mesh(&p, &Limits::default()), &p);
    assert!(e.contains("truncated"), "{e}");
    // Truncated bodies, binary and ascii.
    for cut in [1, 5, 13, 30, 60] {
        let p = d.join(format!("cut{cut}.ply"));
        std::fs::write(&p, binary_ply(cut % 2 == 0, 4, cut)).unwrap();
        assert_names_file(read_mesh(&p, &Limits::default()), &p);
    }
    let header = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                  element face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let cases: &[(&str, String, &str)] = &[
        ("asciicut.ply", format!("{header}0 0 0\n1 0 0\n0 1 0\n"), "face"),
        ("asciishort.ply", format!("{header}0 0 0\n1 0 0\n0 1 0\n3 0 1\n"), "face"),
        ("asciirange.ply", format!("{header}0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"), "vertex 7"),
        ("asciineg.ply", format!("{header}0 0 0\n1 0 0\n0 1 0\n3 0 1 -1\n"), "vertex -1"),
        ("asciinan.ply", format!("{header}0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n"), "ply"),
        ("notply.ply", "hello\n".to_string(), "header"),
        ("empty.ply", String::new(), "header"),
        ("noz.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n".into(), "`z`"),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = assert_names_file(read_mesh(&p, &Limits::default()), &p);
        assert!(e.contains(needle), "{name}: {e}");
    }
}

/// The bytes of a small valid GLB (the seam square with a texture and a morph target).
fn small_glb(d: &Path) -> Vec<u8> {
    let p = d.join("ok.glb");
    let opts = GlbOptions {
        texture_png: Some(small_png()),
        morph_targets: vec![("a".into(), vec![DVec3::Y; 4])],
        animation: Some(MorphAnimation { name: "a".into(), times: vec![0.0, 1.0], weights: vec![vec![0.0], vec![1.0]] }),
        name: None,
        quality: None,
    };
    write_glb(&p, &seam_square(), &opts).unwrap();
    std::fs::read(&p).unwrap()
}

#[test]
fn bad_glb_files() {
    let d = tmp_dir("bad_glb");
    let ok = small_glb(&d);
    let le = |x: u32| x.to_le_bytes();
    let mut header_only = b"glTF".to_vec();
    header_only.extend_from_slice(&le(2));
    header_only.extend_from_slice(&le(12));
    let mut long_chunk = b"glTF".to_vec();
    long_chunk.extend_from_slice(&le(2));
    long_chunk.extend_from_slice(&le(28));
    long_chunk.extend_from_slice(&le(1000)); // chunk length far beyond the file
    long_chunk.extend_from_slice(b"JSON");
    long_chunk.extend_from_slice(b"{}      ");
    let mut long_header = ok.clone();
    long_header[8..12].copy_from_slice(&le(ok.len() as u32 + 100));
    let mut v1 = ok.clone();
    v1[4..8].copy_from_slice(&le(1));
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.glb", Vec::new(), "truncated"),
        ("magic.glb", b"glTF\x02\x00\x00".to_vec(), "truncated"),
        ("header.glb", header_only, "too short"),
        ("chunk.glb", long_chunk, "chunk 0"),
        ("long.glb", long_header, "truncated"),
        ("version.glb", v1, "version 1"),
        ("cut.glb", ok[..ok.len() / 2].to_vec(), "truncated"),
        ("json.gltf", b"{not json".to_vec(), "line 1"),
        ("text.glb", b"{\"asset\": {}}".to_vec(), "magic"),
    ];
    for (name, bytes, needle) in &cases {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = assert_names_file(read_mesh(&p, &Limits::default()), &p);
        assert!(e.contains(needle), "{name}: {e}");
        assert!(read_glb_morph_targets(&p, &Limits::default()).is_err());
    }

    // Every truncation and many single-byte corruptions: never a panic.
    let p = d.join("sweep.glb");
    for cut in (0..ok.len()).step_by(7) {
        std::fs::write(&p, &ok[..cut]).unwrap();
        assert!(read_mesh(&p, &Limits::default()).is_err(), "cut at {cut}");
    }
    for at in (0..ok.len()).step_by(5) {
        for v in [0xFFu8, b'9'] {
            let mut b = ok.clone();
            b[at] = v;
            std::fs::write(&p, &b).unwrap();
            let _ = read_mesh(&p, &Limits::default());
            let _ = read_glb_morph_targets(&p, &Limits::default());
        }
    }
}

#[test]
fn bad_gltf_json_documents() {
    // Documents whose indices point nowhere (these panic inside the `gltf` crate's validation).
    let d = tmp_dir("bad_gltf");
    let base = |accessors: serde_json::Value, views: serde_json::Value, prim: serde_json::Value| {
        serde_json::json!({
            "asset": {"version": "2.0"},
            "buffers": [{"uri": "data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA", "byteLength": 36}],
            "bufferViews": views,
            "accessors": accessors,
            "meshes": [{"primitives": [prim]}],
            "nodes": [{"mesh": 0}]
        })
    };
    let acc = serde_json::json!([{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}]);
    let view = serde_json::json!([{"buffer": 0, "byteLength": 36}]);
    // The valid one first, to show the data URI works.
    let p = d.join("ok.gltf");
    std::fs::write(&p, serde_json::to_vec(&base(acc.clone(), view.clone(), serde_json::json!({"attributes": {"POSITION": 0}}))).unwrap()).unwrap();
    let m = read_mesh(&p, &Limits::default()).unwrap();
    assert_eq!(m.positions, vec![DVec3::ZERO, DVec3::X, DVec3::Y]);
    assert_eq!(m.triangles, vec![[0, 1, 2]]);
    let cases = [
        ("pos99.gltf", base(acc.clone(), view.clone(), serde_json::json!({"attributes": {"POSITION": 99}})), "accessor 99"),
        (
            "view9.gltf",
            base(
                serde_json::json!([{"bufferView": 9, "componentType": 5126, "count": 3, "type": "VEC3"}]),
                view.clone(),
                serde_json::json!({"attributes": {"POSITION": 0}}),
            ),
            "buffer view 9",
        ),
        (
            "count.gltf",
            base(
                serde_json::json!([{"bufferView": 0, "componentType": 5126, "count": 300, "type": "VEC3"}]),
                view.clone(),
                serde_json::json!({"attributes": {"POSITION": 0}}),
            ),
            "300 elements",
        ),
        (
            "huge.gltf",
            base(
                serde_json::json!([{"componentType": 5126, "count": 4000000000u64, "type": "VEC3"}]),
                view.clone(),
                serde_json::json!({"attributes": {"POSITION": 0}}),
            ),
            "above the limit",
        ),
        (
            "zeros.gltf",
            base(
                serde_json::json!([{"componentType": 5126, "count": 40000000u64, "type": "VEC3"}]),
                view.clone(),
                serde_json::json!({"attributes": {"POSITION": 0}}),
            ),
            "without a bufferView",
        ),
        (
            "viewlen.gltf",
            base(acc.clone(), serde_json::json!([{"buffer": 0, "byteLength": 3600}]), serde_json::json!({"attributes": {"POSITION": 0}})),
            "outside buffer",
        ),
        (
            "stride.gltf",
            base(acc.clone(), serde_json::json!([{"buffer": 0, "byteLength": 36, "byteStride": 4}]), serde_json::json!({"attributes": {"POSITION": 0}})),
            "byteStride",
        ),
        (
            "index.gltf",
            base(
                serde_json::json!([{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}, {"bufferView": 0, "byteOffset": 12, "componentType": 5125, "count": 3, "type": "SCALAR"}]),
                view.clone(),
                serde_json::json!({"attributes": {"POSITION": 0}, "indices": 1}),
            ),
            "out of range",
        ),
        ("nopos.gltf", base(acc.clone(), view.clone(), serde_json::json!({"attributes": {}})), "POSITION"),
    ];
    for (name, doc, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, serde_json::to_vec(&doc).unwrap()).unwrap();
        let e = assert_names_file(read_mesh(&p, &Limits::default()), &p);
        assert!(e.contains(needle), "{name}: {e}");
    }
    // A node cycle is read once, not forever.
    let mut doc = base(acc, view, serde_json::json!({"attributes": {"POSITION": 0}}));
    doc["nodes"] = serde_json::json!([{"mesh": 0, "children": [1]}, {"children": [0]}]);
    doc["scenes"] = serde_json::json!([{"nodes": [0]}]);
    let p = d.join("cycle.gltf");
    std::fs::write(&p, serde_json::to_vec(&doc).unwrap()).unwrap();
    assert_eq!(read_mesh(&p, &Limits::default()).unwrap().triangles.len(), 1);
}

#[test]
fn gltf_sparse_morph_target_and_default_names() {
    // POSITION from a buffer view; one morph target as a sparse accessor without a buffer view
    // (zeros except vertex 1, moved by (0, 0, 5)); no targetNames, no nodes.
    let d = tmp_dir("gltf_sparse");
    let doc = serde_json::json!({
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAAAQAAAAAAAAAAAAAAAACgQA==", "byteLength": 52}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 4}, {"buffer": 0, "byteOffset": 40, "byteLength": 12}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"componentType": 5126, "count": 3, "type": "VEC3", "sparse": {"count": 1,
                "indices": {"bufferView": 1, "componentType": 5125}, "values": {"bufferView": 2}}}
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{"POSITION": 1}]}]}]
    });
    let p = d.join("sparse.gltf");
    std::fs::write(&p, serde_json::to_vec(&doc).unwrap()).unwrap();
    let set = read_glb_morph_targets(&p, &Limits::default()).unwrap();
    assert_eq!(set.names, vec!["target_0".to_string()]);
    assert_eq!(set.deltas, vec![vec![DVec3::ZERO, DVec3::new(0.0, 0.0, 5.0), DVec3::ZERO]]);
    assert_eq!(set.animation, None);
}

/// CRC-32 (PNG's), to patch chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

#[test]
fn png_decompression_bomb_is_refused() {
    let d = tmp_dir("png_bomb");
    let mut png = small_png();
    // IHDR data is bytes 16..29 (width, height, …), its CRC at 29..33 over bytes 12..29.
    png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let crc = crc32(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    let p = d.join("bomb.png");
    std::fs::write(&p, &png).unwrap();
    let r = load_texture(&TextureRef::File(p.clone()), &Limits::default());
    let e = r.as_ref().map(|_| ()).expect_err("bomb accepted").to_string();
    assert!(e.contains("bomb.png"), "{e}");
    assert!(matches!(r, Err(Error::LimitExceeded { .. })), "{e}");
    let r = load_texture(&TextureRef::Embedded { mime: "image/png".into(), bytes: png }, &Limits::default());
    assert!(matches!(r, Err(Error::LimitExceeded { .. })));
    // Not a PNG at all; a truncated PNG.
    std::fs::write(&p, b"hello").unwrap();
    assert!(err_text(load_texture(&TextureRef::File(p.clone()), &Limits::default())).contains("bomb.png"));
    let good = small_png();
    std::fs::write(&p, &good[..good.len() - 20]).unwrap();
    assert!(err_text(load_texture(&TextureRef::File(p.clone()), &Limits::default())).contains("bomb.png"));
    // Tight limits refuse a valid image.
    std::fs::write(&p, &good).unwrap();
    let lim = Limits { max_image_pixels: 3, ..Limits::default() };
    assert!(matches!(load_texture(&TextureRef::File(p.clone()), &lim), Err(Error::LimitExceeded { .. })));
}

// ------------------------------------------------------------------------------------------
// JSON, landmarks, atomic writes, PNG

#[test]
fn json_helpers_and_malformed_json() {
    let d = tmp_dir("json");
    let p = d.join("report.json");
    let v = serde_json::json!({"fitting_error": 0.0297, "n": 11904});
    write_json(&p, &v).unwrap();
    assert!(std::fs::read_to_string(&p).unwrap().ends_with("}\n"));
    let back: serde_json::Value = read_json(&p).unwrap();
    assert_eq!(back, v);
    let bad = d.join("bad.json");
    std::fs::write(&bad, "{\n  \"landmarks\": [\n    {\"name\": \"a\", \"vertex\": 1},,\n  ]\n}\n").unwrap();
    let e = err_text(read_source_landmarks(&bad));
    assert!(e.contains("bad.json") && e.contains("line 3"), "{e}");
    let e = err_text(read_json::<serde_json::Value>(&bad));
    assert!(e.contains("bad.json") && e.contains("line 3"), "{e}");
}

#[test]
fn landmark_files_round_trip_and_validation() {
    let d = tmp_dir("landmarks");
    let t = vec![
        TargetLandmark { name: "nose_tip".into(), position: [0.1, 0.2, 0.3], triangle: Some(5), barycentric: Some([0.2, 0.3, 0.5]) },
        TargetLandmark { name: "chin".into(), position: [-1.0, 2.0, 1e-9], triangle: None, barycentric: None },
    ];
    let p = d.join("target.json");
    write_target_landmarks(&p, &t).unwrap();
    assert_eq!(read_target_landmarks(&p).unwrap(), t);
    let s = vec![SourceLandmark { name: "nose_tip".into(), vertex: 12 }, SourceLandmark { name: "chin".into(), vertex: 0 }];
    write_source_landmarks(d.join("source.json"), &s).unwrap();
    assert_eq!(read_source_landmarks(d.join("source.json")).unwrap(), s);

    let cases: &[(&str, &str, &str)] = &[
        ("dup.json", r#"{"landmarks": [{"name": "a", "vertex": 1}, {"name": "a", "vertex": 2}]}"#, "duplicate landmark name `a`"),
        ("empty.json", r#"{"landmarks": []}"#, "no landmarks"),
        ("neg.json", r#"{"landmarks": [{"name": "a", "vertex": -1}]}"#, "landmarks[0]"),
        ("missing.json", r#"{"landmarks": [{"name": "a"}]}"#, "vertex"),
        ("other.json", r#"{"points": [[0, 0, 0]]}"#, "vertex_indices"),
        ("ibugdup.json", r#"{"ibug68_index": [3, 3], "vertex_indices": [1, 2]}"#, "ibug_03"),
        ("ibuglen.json", r#"{"ibug68_index": [3], "vertex_indices": [1, 2]}"#, "ibug68_index"),
        ("array.json", "[1, 2]", "landmarks"),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = err_text(read_source_landmarks(&p));
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
    let cases: &[(&str, &str, &str)] = &[
        ("tdup.json", r#"{"ibug68_index": [8, 8], "points": [[0, 0, 0], [1, 1, 1]]}"#, "duplicate"),
        ("tbig.json", r#"{"landmarks": [{"name": "a", "position": [1e999, 0, 0]}]}"#, "tbig.json"),
        ("tshort.json", r#"{"points": [[0, 0]]}"#, "points[0]"),
        ("tpos.json", r#"{"landmarks": [{"name": "a", "position": [0, 0]}]}"#, "landmarks[0]"),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = err_text(read_target_landmarks(&p));
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
    let bad = vec![TargetLandmark { name: "a".into(), position: [f64::NAN, 0.0, 0.0], triangle: None, barycentric: None }];
    assert!(err_text(write_target_landmarks(d.join("nan.json"), &bad)).contains("non-finite"));
    assert!(!d.join("nan.json").exists());
}

#[test]
fn write_atomic_replaces_and_cleans_up() {
    let d = tmp_dir("atomic");
    let p = d.join("out.txt");
    write_atomic(&p, b"one").unwrap();
    write_atomic(&p, b"two").unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b"two");
    let names: Vec<_> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, vec![std::ffi::OsString::from("out.txt")]);
    // Into a missing directory: an error naming the file, nothing left behind.
    let e = err_text(write_atomic(d.join("no/such/dir/x.txt"), b"x"));
    assert!(e.contains("x.txt"), "{e}");
    // Over a directory: the rename fails, the temporary file is removed.
    std::fs::create_dir(d.join("sub")).unwrap();
    std::fs::write(d.join("sub/keep"), b"k").unwrap();
    assert!(write_atomic(d.join("sub"), b"x").is_err());
    let names: Vec<_> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn save_png_round_trip() {
    let d = tmp_dir("png");
    let img = image::RgbaImage::from_fn(3, 2, |x, y| image::Rgba([x as u8 * 80, y as u8 * 100, 7, 255]));
    let p = d.join("t.png");
    save_png(&p, &img).unwrap();
    assert_eq!(load_texture(&TextureRef::File(p), &Limits::default()).unwrap(), img);
}

#[test]
fn quality_attributes_follow_the_seam_split_vertices_and_bad_ones_are_refused() {
    let d = tmp_dir("quality");
    let m = seam_square();
    let n = m.positions.len();
    let q = GlbQuality { confidence: (0..n).map(|i| 0.25 * i as f32).collect(), provenance: (0..n).map(|i| (i % 3) as u8).collect(), colors: false };
    let p = d.join("q.glb");
    write_glb(&p, &m, &GlbOptions { quality: Some(q.clone()), ..Default::default() }).unwrap();
    let (doc, buffers, _) = gltf::import(&p).unwrap();
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    let original: Vec<u32> =
        serde_json::from_str::<serde_json::Value>(doc.meshes().next().unwrap().extras().as_ref().unwrap().get()).unwrap()["original_vertex_index"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
    let bytes = |name: &str| -> (Vec<u8>, usize, gltf::accessor::DataType) {
        let (_, a) = prim.attributes().find(|(s, _)| s.to_string() == name).unwrap_or_else(|| panic!("{name} missing"));
        let v = a.view().unwrap();
        let stride = v.stride().unwrap_or(a.size());
        let b = &buffers[v.buffer().index()].0[v.offset() + a.offset()..];
        ((0..a.count()).flat_map(|k| b[k * stride..k * stride + a.size()].to_vec()).collect(), stride, a.data_type())
    };
    let (conf, _, t) = bytes("_FR_CONFIDENCE");
    assert_eq!(t, gltf::accessor::DataType::F32);
    let conf: Vec<f32> = conf.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let (prov, stride, t) = bytes("_FR_PROVENANCE");
    assert_eq!((t, stride), (gltf::accessor::DataType::U8, 4), "unsigned bytes, each element aligned to 4 bytes");
    assert!(original.len() > n, "the square is seam-split");
    for (k, &o) in original.iter().enumerate() {
        assert_eq!((conf[k], prov[k]), (q.confidence[o as usize], q.provenance[o as usize]), "GLB vertex {k}");
    }
    assert!(prim.attributes().all(|(s, _)| s != gltf::Semantic::Colors(0)), "COLOR_0 only when asked");
    write_glb(&p, &m, &GlbOptions { quality: Some(GlbQuality { colors: true, ..q.clone() }), ..Default::default() }).unwrap();
    let (doc, ..) = gltf::import(&p).unwrap();
    assert!(doc.meshes().next().unwrap().primitives().next().unwrap().attributes().any(|(s, _)| s == gltf::Semantic::Colors(0)));
    assert_eq!(crate::quality::confidence_color(0.0), [1.0, 0.0, 0.0]);
    assert_eq!(crate::quality::confidence_color(0.5), [1.0, 1.0, 0.0]);
    assert_eq!(crate::quality::confidence_color(1.0), [0.0, 1.0, 0.0]);
    // Wrong counts and non-finite values: an error naming the file, nothing written.
    let bad = d.join("bad.glb");
    let short = GlbQuality { provenance: vec![0; n - 1], ..q.clone() };
    assert!(err_text(write_glb(&bad, &m, &GlbOptions { quality: Some(short), ..Default::default() })).contains("bad.glb"));
    let nan = GlbQuality { confidence: vec![f32::NAN; n], ..q };
    assert!(err_text(write_glb(&bad, &m, &GlbOptions { quality: Some(nan), ..Default::default() })).contains("not finite"));
    assert!(!bad.exists());
}

#[test]
fn retarget_scaling_reads_the_prior_fit_beside_the_registered_mesh_or_says_why_not() {
    use crate::animation::ScaleMode;
    let d = tmp_dir("retarget_scaling");
    let mesh = d.join("registered.obj");
    std::fs::write(&mesh, "v 0 0 0\n").unwrap();
    let report = |n: usize, fit: &str| format!(r#"{{"tool": "fr", "registration": {{"source_vertices": {n}, "basis_fit": {fit}}}}}"#);
    let fit = r#"{"target_from_source": {"scale": 2.5, "rotation": [[0, -1, 0], [1, 0, 0], [0, 0, 1]], "translation": [1, 2, 3]}}"#;

    // No report beside it: auto falls back to the Jacobian and says why; `prior` is an error.
    let s = retarget_scaling(None, ReportSource::Beside(&mesh), 4).unwrap();
    assert_eq!((s.mode, s.requested), (ScaleMode::Jacobian, "auto"));
    assert!(s.note.unwrap().contains("no registration report"));
    let e = retarget_scaling(Some(ScaleMode::Prior), ReportSource::Beside(&mesh), 4).unwrap_err().to_string();
    assert!(e.contains("registered.obj") && e.contains("report.json"), "{e}");

    // A registration's report with a prior fit: auto uses it; rows are read row-major.
    std::fs::write(d.join("report.json"), report(4, fit)).unwrap();
    let s = retarget_scaling(None, ReportSource::Beside(&mesh), 4).unwrap();
    assert_eq!(s.mode, ScaleMode::Prior);
    let pose = s.prior_pose.unwrap();
    assert_eq!(pose.scale, 2.5);
    assert!((pose.rotation * DVec3::X).distance(DVec3::Y) < 1e-12, "{:?}", pose.rotation);
    assert!(s.registration_report.unwrap().ends_with("report.json"));
    // A named mode is used as named.
    assert_eq!(retarget_scaling(Some(ScaleMode::Jacobian), ReportSource::Beside(&mesh), 4).unwrap().mode, ScaleMode::Jacobian);

    // Another source's report: auto falls back (the note names the file and the counts); named, an error.
    let s = retarget_scaling(None, ReportSource::Beside(&mesh), 5).unwrap();
    assert_eq!(s.mode, ScaleMode::Jacobian);
    assert!(s.note.unwrap().contains("4 vertices"));
    let e = retarget_scaling(None, ReportSource::Named(&d.join("report.json")), 5).unwrap_err().to_string();
    assert!(e.contains("report.json") && e.contains("5"), "{e}");

    // A registration without a prior fit; a report that is not a registration's; malformed JSON.
    std::fs::write(d.join("report.json"), report(4, "null")).unwrap();
    let s = retarget_scaling(None, ReportSource::Beside(&mesh), 4).unwrap();
    assert_eq!(s.mode, ScaleMode::Jacobian);
    assert!(s.note.unwrap().contains("no prior fit"));
    assert!(retarget_scaling(Some(ScaleMode::Prior), ReportSource::Beside(&mesh), 4).unwrap_err().to_string().contains("no prior fit"));
    for (bad, says) in [
        (r#"{"tool": "fr"}"#, "registration"),
        ("{not json", "line 1"),
        (&report(4, r#"{"target_from_source": {"scale": 1, "rotation": [1, 2]}}"#), "rotation"),
    ] {
        std::fs::write(d.join("bad.json"), bad).unwrap();
        let e = retarget_scaling(None, ReportSource::Named(&d.join("bad.json")), 4).unwrap_err().to_string();
        assert!(e.contains("bad.json") && e.contains(says), "{e}");
    }
    // In memory (a Python Registration's report).
    let s = retarget_scaling(None, ReportSource::Text(&report(4, fit)), 4).unwrap();
    assert_eq!(s.mode, ScaleMode::Prior);
    assert!(retarget_scaling(None, ReportSource::Text("{"), 4).is_err());
    assert_eq!(retarget_scaling(None, ReportSource::Nothing, 4).unwrap().mode, ScaleMode::Jacobian);
}
