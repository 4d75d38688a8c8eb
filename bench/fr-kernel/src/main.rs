//! `fr-kernel`: fr-core's kernels behind the `--external` contract of the peer benchmarks
//! (`../shared/peers/README.md`), so that they are timed in the same run as Open3D, trimesh and
//! numpy on the same files. Each operation reads its inputs, times only the kernel, writes its
//! per-item result to `--out` (.npy) where the contract has one, and prints one JSON line with
//! `seconds` (kernel time) and what else the harness checks.
//!
//! ```text
//! fr-kernel icp SRC TGT --iters N --max-dist D [--init T.txt]   -> seconds, rmse, fitness, transformation
//! fr-kernel tps SRC_LM DST_LM POINTS --out OUT [--f32]           -> seconds (fit + warp); OUT (V,3)
//! fr-kernel raycast MESH ORIGINS DIRS --both 0|1 --out OUT       -> seconds; OUT (2N,) first-hit t, inf = miss
//! fr-kernel closest MESH QUERY --out OUT                         -> seconds; OUT (N,) distances
//! fr-kernel subdivide IN.obj OUT.obj [--levels L]                -> midpoint subdivision keeping UVs (scale tests)
//! ```
//! `--threads N` sets the rayon pool (default: all CPUs); `--repeat R` runs the raycast or closest
//! kernel R times in the process and reports the median of runs 2..R (run 1 is a warm-up, as the
//! harness gives the in-process peers). Points are `.npy` (N,3) float64/float32
//! or the vertices of any mesh fr reads.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use fr_core::bvh::Bvh;
use fr_core::icp::{self, Cloud, IcpParams, IcpTarget};
use fr_core::rigid::Similarity;
use fr_core::spatial::PointTree;
use fr_core::tps::Tps;
use fr_core::{Mesh, UvChannel, io};
use glam::{DMat3, DVec2, DVec3};
use serde_json::json;

#[derive(Parser)]
#[command(name = "fr-kernel", about = "fr-core kernels for side-by-side peer benchmarks")]
struct Cli {
    /// Rayon threads (default: all CPUs).
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// Runs of the query kernel (raycast, closest) in this process. With more than one, the
    /// first is a warm-up and `seconds` is the median of the others — what the peers' harness
    /// does for the in-process libraries it times. Default 1: one cold run.
    #[arg(long, global = true, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    repeat: u32,
    #[command(subcommand)]
    op: Op,
}

#[derive(Subcommand)]
enum Op {
    /// Point-to-point ICP with a fixed iteration count (Open3D's loop: ITERS+1 searches, ITERS fits).
    Icp {
        source: PathBuf,
        target: PathBuf,
        #[arg(long)]
        iters: usize,
        /// Maximum correspondence distance, target units.
        #[arg(long)]
        max_dist: f64,
        /// Initial 4×4 transform (text); default identity.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// TPS fit (φ = r, affine) and warp of POINTS.
    Tps {
        src_landmarks: PathBuf,
        dst_landmarks: PathBuf,
        points: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Evaluate the kernel sum in f32 (`Tps::warp_f32`) instead of f64 (`Tps::warp`).
        #[arg(long)]
        f32: bool,
        /// With --f32: also run the f64 warp (untimed) and report the max deviation from it.
        #[arg(long)]
        compare_f64: bool,
    },
    /// First hit along +dir (and −dir with --both 1) from every origin.
    Raycast {
        mesh: PathBuf,
        origins: PathBuf,
        directions: PathBuf,
        #[arg(long, default_value_t = 1)]
        both: u8,
        #[arg(long)]
        out: PathBuf,
    },
    /// Distance from every query point to the mesh surface.
    Closest {
        mesh: PathBuf,
        query: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Midpoint subdivision (each triangle into 4), UVs subdivided alike; writes OBJ.
    Subdivide {
        input: PathBuf,
        output: PathBuf,
        #[arg(long, default_value_t = 1)]
        levels: usize,
    },
}

fn main() {
    if let Err(e) = run() {
        eprintln!("fr-kernel: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n.max(1)).build_global().context("thread pool")?;
    }
    let threads = rayon::current_num_threads();
    let out = match cli.op {
        Op::Icp { source, target, iters, max_dist, init } => {
            let src = read_points(&source)?;
            let tgt = read_points(&target)?;
            let init = match init {
                Some(p) => read_matrix4(&p)?,
                None => Similarity::IDENTITY,
            };
            let c0 = cpu_seconds();
            let t0 = Instant::now();
            let tree = PointTree::new(&tgt);
            let build = t0.elapsed().as_secs_f64();
            let d = tree.bounds().diagonal();
            // Negative epsilons: the stop tests never fire, exactly `iters` iterations run.
            let params = IcpParams {
                max_iterations: iters,
                transformation_epsilon: -1.0,
                fitness_epsilon: -1.0,
                max_correspondence_distance: Some(max_dist / d),
                ..Default::default()
            };
            let r = icp::icp(Cloud::new(&src), IcpTarget::new(&tree), init, &params)?;
            let secs = t0.elapsed().as_secs_f64();
            let cpu = cpu_seconds().zip(c0).map(|(a, b)| a - b);
            let t = r.target_from_source;
            let m = t.rotation * t.scale;
            let row = |i: usize| vec![m.col(0)[i], m.col(1)[i], m.col(2)[i], t.translation[i]];
            json!({"seconds": secs, "build_seconds": build, "per_iteration_seconds": (secs - build) / iters.max(1) as f64,
                   "iterations": r.iterations, "rmse": r.rmse_abs, "fitness": r.fitness,
                   "transformation": [row(0), row(1), row(2), vec![0.0, 0.0, 0.0, 1.0]], "cpu_seconds": cpu, "threads": threads})
        }
        Op::Tps { src_landmarks, dst_landmarks, points, out, f32, compare_f64 } => {
            let c = read_points(&src_landmarks)?;
            let y = read_points(&dst_landmarks)?;
            let x = read_points(&points)?;
            let c0 = cpu_seconds();
            let t0 = Instant::now();
            let tps = Tps::fit(&c, &y, 0.0)?;
            let fit = t0.elapsed().as_secs_f64();
            let w = if f32 { tps.warp_f32(&x) } else { tps.warp(&x) };
            let secs = t0.elapsed().as_secs_f64();
            let cpu = cpu_seconds().zip(c0).map(|(a, b)| a - b);
            write_npy(&out, &w.iter().flat_map(|p| p.to_array()).collect::<Vec<f64>>(), &[w.len(), 3])?;
            let dev = (f32 && compare_f64).then(|| tps.warp(&x).iter().zip(&w).map(|(a, b)| (*a - *b).abs().max_element()).fold(0.0, f64::max));
            json!({"seconds": secs, "fit_seconds": fit, "warp_seconds": secs - fit, "K": c.len(), "V": x.len(),
                   "precision": if f32 { "f32" } else { "f64" }, "max_abs_diff_vs_f64": dev, "cpu_seconds": cpu, "threads": threads})
        }
        Op::Raycast { mesh, origins, directions, both, out } => {
            let mesh = io::read_mesh_default(&mesh)?;
            let o = read_points(&origins)?;
            let d = read_points(&directions)?;
            if o.len() != d.len() {
                bail!("{} origins but {} directions", o.len(), d.len());
            }
            let t0 = Instant::now();
            let bvh = Bvh::from_mesh(&mesh);
            let build = t0.elapsed().as_secs_f64();
            // The library's batch casts (Morton order, interleaved traversals, in parallel); both
            // ways: one traversal per origin, bit-identical to two `ray_hit`s.
            let (timing, hits) = timed(cli.repeat, || {
                if both != 0 {
                    bvh.ray_hits_both_ways(&o, &d, f64::INFINITY)
                } else {
                    bvh.ray_hits(&o, &d, 0.0, f64::INFINITY).into_iter().map(|h| (h, None)).collect()
                }
            });
            let tof = |h: Option<fr_core::bvh::RayHit>| h.map_or(f64::INFINITY, |h| h.t);
            let mut t: Vec<f64> = hits.iter().map(|h| tof(h.0)).collect();
            if both != 0 {
                t.extend(hits.iter().map(|h| tof(h.1)));
            }
            write_npy(&out, &t, &[t.len()])?;
            json!({"seconds": timing.seconds, "build_seconds": build, "rays": t.len(), "hits": t.iter().filter(|h| h.is_finite()).count(),
                   "rays_per_s": t.len() as f64 / timing.seconds, "cpu_seconds": timing.cpu_seconds, "runs_seconds": timing.runs, "threads": threads})
        }
        Op::Closest { mesh, query, out } => {
            let mesh = io::read_mesh_default(&mesh)?;
            let q = read_points(&query)?;
            let t0 = Instant::now();
            let bvh = Bvh::from_mesh(&mesh);
            let build = t0.elapsed().as_secs_f64();
            let (timing, cps) = timed(cli.repeat, || bvh.closest_points(&q, f64::INFINITY));
            let dist: Vec<f64> = cps.iter().map(|c| c.map_or(f64::INFINITY, |c| c.distance)).collect();
            write_npy(&out, &dist, &[dist.len()])?;
            json!({"seconds": timing.seconds, "build_seconds": build, "queries": dist.len(), "queries_per_s": dist.len() as f64 / timing.seconds,
                   "cpu_seconds": timing.cpu_seconds, "runs_seconds": timing.runs, "threads": threads})
        }
        Op::Subdivide { input, output, levels } => {
            let mut mesh = io::read_mesh_default(&input)?;
            let t0 = Instant::now();
            for _ in 0..levels {
                mesh = subdivide(&mesh);
            }
            let secs = t0.elapsed().as_secs_f64();
            if io::same_file(&input, &output) {
                bail!("{}: refusing to write over the input", output.display());
            }
            io::write_obj(&output, &mesh, None)?;
            json!({"seconds": secs, "vertices": mesh.positions.len(), "triangles": mesh.triangles.len(), "uv": mesh.uv.is_some()})
        }
    };
    println!("{out}");
    Ok(())
}

/// Timing of a kernel run `repeat` times: `seconds` is the one run's time, or with more runs
/// the median of all but the first (a warm-up); `cpu_seconds` is the CPU time of the same runs.
struct Timing {
    seconds: f64,
    cpu_seconds: Option<f64>,
    runs: Vec<f64>,
}

/// Runs `kernel` `repeat` times (at least once) and returns the timing and the last result.
fn timed<T>(repeat: u32, mut kernel: impl FnMut() -> T) -> (Timing, T) {
    let (mut runs, mut cpus) = (Vec::new(), Vec::new());
    let mut once = || {
        let c = cpu_seconds();
        let t = Instant::now();
        let r = kernel();
        runs.push(t.elapsed().as_secs_f64());
        cpus.push(cpu_seconds().zip(c).map(|(a, b)| a - b));
        r
    };
    let mut last = once();
    for _ in 1..repeat {
        drop(last);
        last = once();
    }
    // Run 1 alone, or the median of runs 2.. (run 1 a warm-up).
    let skip = usize::from(runs.len() > 1);
    let mut idx: Vec<usize> = (skip..runs.len()).collect();
    idx.sort_by(|&a, &b| runs[a].total_cmp(&runs[b]));
    let m = idx[idx.len() / 2];
    (Timing { seconds: runs[m], cpu_seconds: cpus[m], runs }, last)
}

/// CPU seconds (user + system, all threads) of this process so far, from `/proc/self/stat`
/// (10 ms resolution); `None` where that file does not exist.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Midpoint subdivision: every edge gets its midpoint (shared by both triangles), every triangle
/// becomes four. The UV channel, which has its own indices, is subdivided the same way.
fn subdivide(m: &Mesh) -> Mesh {
    fn split<T: Copy + std::ops::Add<Output = T> + std::ops::Mul<f64, Output = T>>(verts: &mut Vec<T>, tris: &[[u32; 3]]) -> Vec<[u32; 3]> {
        let mut mid: HashMap<(u32, u32), u32> = HashMap::with_capacity(tris.len() * 3 / 2);
        let mut out = Vec::with_capacity(tris.len() * 4);
        for &[a, b, c] in tris {
            let mut m = |i: u32, j: u32| -> u32 {
                *mid.entry((i.min(j), i.max(j))).or_insert_with(|| {
                    verts.push((verts[i as usize] + verts[j as usize]) * 0.5);
                    verts.len() as u32 - 1
                })
            };
            let (ab, bc, ca) = (m(a, b), m(b, c), m(c, a));
            out.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        out
    }
    let mut positions = m.positions.clone();
    let triangles = split(&mut positions, &m.triangles);
    let uv = m.uv.as_ref().map(|uv| {
        let mut coords: Vec<DVec2> = uv.coords.clone();
        let triangles = split(&mut coords, &uv.triangles);
        UvChannel { coords, triangles }
    });
    Mesh { positions, triangles, uv, texture: m.texture.clone() }
}

/// Points from `.npy` (N,3) float64/float32 (C order) or the vertices of a mesh.
fn read_points(path: &Path) -> Result<Vec<DVec3>> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")) {
        let (data, shape) = read_npy(path)?;
        if shape.len() != 2 || shape[1] != 3 {
            bail!("{}: expected an (N, 3) array, got shape {shape:?}", path.display());
        }
        Ok(data.chunks_exact(3).map(|c| DVec3::new(c[0], c[1], c[2])).collect())
    } else {
        Ok(io::read_mesh_default(path)?.positions)
    }
}

/// A 4×4 transform in text (rows); the upper 3×3 must be a rotation times a uniform scale.
fn read_matrix4(path: &Path) -> Result<Similarity> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let v: Vec<f64> = text.split_whitespace().map(str::parse).collect::<Result<_, _>>().with_context(|| format!("{}: not numbers", path.display()))?;
    if v.len() != 16 {
        bail!("{}: expected 16 numbers (a 4×4 matrix), got {}", path.display(), v.len());
    }
    let m = DMat3::from_cols(DVec3::new(v[0], v[4], v[8]), DVec3::new(v[1], v[5], v[9]), DVec3::new(v[2], v[6], v[10]));
    let scale = m.determinant().cbrt();
    if scale.is_nan() || scale <= 0.0 {
        bail!("{}: the 3×3 part is not a rotation", path.display());
    }
    Ok(Similarity { rotation: m * (1.0 / scale), translation: DVec3::new(v[3], v[7], v[11]), scale })
}

/// Minimal `.npy` reader: little-endian float64 or float32, C order.
fn read_npy(path: &Path) -> Result<(Vec<f64>, Vec<usize>)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let bad = |why: &str| anyhow::anyhow!("{}: not a supported .npy file ({why})", path.display());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("no NUMPY magic"));
    }
    let (hlen, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        let len: [u8; 4] = bytes.get(8..12).ok_or_else(|| bad("short header"))?.try_into()?;
        (u32::from_le_bytes(len) as usize, 12)
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).ok_or_else(|| bad("short header"))?)?;
    let descr = header.split("'descr':").nth(1).and_then(|s| s.split('\'').nth(1)).ok_or_else(|| bad("no descr"))?;
    if header.contains("'fortran_order': True") {
        return Err(bad("Fortran order"));
    }
    let shape_s = header.split("'shape':").nth(1).and_then(|s| s.split('(').nth(1)).and_then(|s| s.split(')').next()).ok_or_else(|| bad("no shape"))?;
    let shape: Vec<usize> = shape_s.split(',').map(str::trim).filter(|s| !s.is_empty()).map(str::parse).collect::<Result<_, _>>().map_err(|_| bad("shape"))?;
    let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(|| bad("shape too large"))?;
    let body = &bytes[start + hlen..];
    let data: Vec<f64> = match descr {
        "<f8" => body.as_chunks::<8>().0.iter().take(n).map(|c| f64::from_le_bytes(*c)).collect(),
        "<f4" => body.as_chunks::<4>().0.iter().take(n).map(|c| f32::from_le_bytes(*c) as f64).collect(),
        other => return Err(bad(&format!("dtype {other}"))),
    };
    if data.len() != n {
        return Err(bad("truncated data"));
    }
    Ok((data, shape))
}

/// Writes a little-endian float64 `.npy` (v1.0 header), atomically.
fn write_npy(path: &Path, data: &[f64], shape: &[usize]) -> Result<()> {
    let shape_s = match shape {
        [n] => format!("({n},)"),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 8);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    io::write_atomic(path, &bytes)?;
    Ok(())
}
