//! Texture transfer benchmarks:
//! - `line_hits_1M`: 1M line casts (both directions along the normal, nearest hit, max 5 % of the
//!   diagonal) from points near the surface of a generated 500 000-triangle closed torus, with the
//!   texture module's normal-agreement test (60°) as the accept callback — rays per second;
//! - `synthesize_2048`: the full texture synthesis at 2048² for ICT → Lee Perry-Smith (the fit is
//!   computed once, outside the timing, by fr's automatic registration).
//!
//! Run briefly: `cargo bench -p fr-core --bench texture -- --warm-up-time 1 --measurement-time 5`.

use std::hint::black_box;
use std::path::Path;

mod common;

use common::{QUERIES, near_surface, torus};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use fr_core::Mesh;
use fr_core::bvh::Bvh;
use fr_core::io;
use fr_core::pipeline::{self, InputNames, RegisterInput, RegisterParams};
use fr_core::texture::{self, TextureParams, TextureTarget};

fn ict_on_lee() -> (Mesh, Mesh, fr_core::texture::RgbaImage) {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets");
    let src = io::read_mesh_default(assets.join("ict_face/ict_face_neutral.obj")).unwrap();
    let lm = io::read_source_landmarks(assets.join("ict_face/landmarks.json")).unwrap();
    let lee = io::read_mesh_default(assets.join("lee_perry_smith/lee_perry_smith.obj")).unwrap();
    let tex = io::load_texture_default(lee.texture.as_ref().unwrap()).unwrap();
    let input = RegisterInput { source: &src, source_landmarks: &lm, target: &lee, target_landmarks: None, names: InputNames::default() };
    let fitted = pipeline::register(&input, &RegisterParams::default(), None).unwrap().fitted;
    (fitted, lee, tex)
}

fn bench(c: &mut Criterion) {
    let mesh = torus(7);
    let diag = mesh.bounds().diagonal();
    let bvh = Bvh::from_mesh(&mesh);
    let fnormals = mesh.face_normals();
    eprintln!("torus: {} triangles; rayon threads: {}", mesh.triangles.len(), rayon::current_num_threads());
    let (origins, dirs) = near_surface(&mesh, 0.01 * diag, 1);
    let max_t = 0.05 * diag;
    let cos = 60f64.to_radians().cos();
    let accept = |q: usize, f: u32, _t: f64| fnormals[f as usize].dot(dirs[q]) >= cos;
    let hits = bvh.line_hits_filtered(&origins, &dirs, max_t, accept);
    eprintln!("line_hits: {} of {QUERIES} hit", hits.iter().filter(|h| h.is_some()).count());

    let mut g = c.benchmark_group("texture");
    g.sample_size(10);
    g.throughput(Throughput::Elements(QUERIES as u64));
    g.bench_function("line_hits_1M", |b| b.iter(|| bvh.line_hits(black_box(&origins), black_box(&dirs), max_t)));
    g.bench_function("line_hits_filtered_1M", |b| b.iter(|| bvh.line_hits_filtered(black_box(&origins), black_box(&dirs), max_t, accept)));

    let (fitted, lee, tex) = ict_on_lee();
    let params = TextureParams::default();
    let s = texture::synthesize_texture(&fitted, &TextureTarget::new(&lee, "lee").unwrap(), &tex, None, &params).unwrap();
    eprintln!("ICT → Lee 2048²: {:?}", s.report);
    g.throughput(Throughput::Elements(s.report.layout_texels));
    g.bench_function("synthesize_2048_ict_lee", |b| {
        b.iter(|| {
            // Includes the target BVH build, as a caller pays it.
            let tt = TextureTarget::new(black_box(&lee), "lee").unwrap();
            texture::synthesize_texture(black_box(&fitted), &tt, &tex, None, &params).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
