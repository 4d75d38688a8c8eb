//! Generates the bundled ICT face's region set and marker set, deterministically, from the
//! neutral mesh's geometry and its 68 iBUG landmarks:
//!
//! ```text
//! cargo run --release -p fr-core --example ict_regions -- assets/ict_face [PREVIEW.png]
//! ```
//!
//! writes `regions.json` and `markers.json` into that folder (and, optionally, a front-view
//! picture of the labels).
//!
//! Method. *Anatomical regions*: every region has seed points built from landmarks (brow
//! points, lid points, lip points, points between landmarks for the cheeks and forehead, …). Each
//! triangle takes the label of the nearest seed (3-D distance from its centroid), or none beyond
//! 0.6 × the outer-eye distance (IOD), which leaves the ears, neck and back of the head out. Each
//! region is then cleaned until it is a topological disc: only its largest edge-connected piece
//! is kept, enclosed holes are filled, and "pinch" vertices (where the region touches itself at a
//! vertex) are resolved by dropping the smaller fans. *Parts*: MVC from a region's loop cannot
//! follow motion that varies inside it (the floor of the method), so each anatomical region is
//! split into parts of about [`PART`] vertices (farthest-point seeds over its triangles, nearest
//! seed), cleaned the same way within their region (pieces cleaning drops join a neighbouring part
//! of the same region), and named `region.k`. The part size is the coarsest of those tried
//! (50, 70, 100, 120, 150, 200, 300 vertices) whose MVC floor on the *training* poses (the 53 morph targets, interiors from
//! their true boundary) is under 10 %. The boundary loop of each part is its boundary edge cycle
//! (counter-clockwise seen from outside; eye and mouth openings become parts of the lid and lip
//! loops), and the interior its other vertices. The result is validated by
//! `fr_core::animation::RegionSet::new` before it is written.
//!
//! *Markers* ([`MARKERS`]): greedy forward selection, from the training poses only, of the
//! vertex that most lowers the cross-validated error of the ridge map markers → boundary (see
//! `greedy_markers`); candidates are front-facing face vertices. Each is named after its
//! anatomical region.
//!
//! Finally the figures of the issue's two marker-training protocols are printed (53 poses →
//! the 121-frame clip; first half of the clip → second half), for information: nothing above
//! depends on them.

use std::collections::HashMap;
use std::path::PathBuf;

use fr_core::animation::RegionSet;
use fr_core::io::{self, Marker, RegionFile, RegionSpec};
use fr_core::topology::Edges;
use glam::DVec3;

/// Vertices per part when an anatomical region is subdivided.
const PART: usize = 100;
/// Markers placed.
const MARKERS: usize = 20;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(args.first().map(String::as_str).unwrap_or("assets/ict_face"));
    let mesh = io::read_mesh(dir.join("ict_face_neutral.obj"), &io::Limits::default())?;
    let lms = io::read_source_landmarks(dir.join("landmarks.json"))?;
    let lm: HashMap<usize, DVec3> =
        lms.iter().filter_map(|l| l.name.strip_prefix("ibug_").and_then(|s| s.parse().ok()).map(|k: usize| (k, mesh.positions[l.vertex as usize]))).collect();
    let p = |k: usize| lm[&k];
    let lerp = |a: DVec3, b: DVec3, t: f64| a + (b - a) * t;
    let mean = |ks: &[usize]| ks.iter().map(|&k| p(k)).sum::<DVec3>() / ks.len() as f64;
    let iod = p(36).distance(p(45));
    let up = DVec3::Y;

    let mut seeds: Vec<(&str, Vec<DVec3>)> = Vec::new();
    let fh = |x: DVec3| x + up * 0.55 * iod;
    seeds.push(("forehead", vec![fh(p(19)), fh(p(24)), fh(lerp(p(21), p(22), 0.5)), fh(p(17)) + up * 0.1 * iod, fh(p(26)) + up * 0.1 * iod]));
    seeds.push(("brow_r", (17..=21).map(p).collect()));
    seeds.push(("brow_l", (22..=26).map(p).collect()));
    seeds.push(("upper_lid_r", vec![p(37), p(38), mean(&[37, 38]) + up * 0.12 * iod]));
    seeds.push(("lower_lid_r", vec![p(40), p(41), mean(&[40, 41]) - up * 0.12 * iod]));
    seeds.push(("upper_lid_l", vec![p(43), p(44), mean(&[43, 44]) + up * 0.12 * iod]));
    seeds.push(("lower_lid_l", vec![p(46), p(47), mean(&[46, 47]) - up * 0.12 * iod]));
    seeds.push(("nose_bridge", vec![p(27), p(28), lerp(p(28), p(29), 0.5)]));
    seeds.push(("nose_tip", (30..=35).map(p).collect()));
    seeds.push(("cheek_r", vec![lerp(p(2), p(31), 0.5), lerp(p(3), p(48), 0.45), lerp(p(1), p(41), 0.5)]));
    seeds.push(("cheek_l", vec![lerp(p(14), p(35), 0.5), lerp(p(13), p(54), 0.45), lerp(p(15), p(46), 0.5)]));
    seeds.push(("nasolabial_r", vec![lerp(p(31), p(48), 0.5), lerp(p(31), p(48), 0.2) + (p(31) - p(33)) * 0.3]));
    seeds.push(("nasolabial_l", vec![lerp(p(35), p(54), 0.5), lerp(p(35), p(54), 0.2) + (p(35) - p(33)) * 0.3]));
    seeds.push(("upper_lip", vec![p(50), p(51), p(52), p(61), p(62), p(63), lerp(p(33), p(51), 0.5)]));
    seeds.push(("lower_lip", vec![p(56), p(57), p(58), p(65), p(66), p(67)]));
    seeds.push(("chin", vec![p(7), p(8), p(9), lerp(p(57), p(8), 0.5)]));
    seeds.push(("jaw_r", vec![p(3), p(4), p(5), p(6)]));
    seeds.push(("jaw_l", vec![p(10), p(11), p(12), p(13)]));

    let nt = mesh.triangles.len();
    let max_d = 0.6 * iod;
    let mut label: Vec<i32> = (0..nt)
        .map(|f| {
            let [a, b, c] = mesh.corners(f);
            let x = (a + b + c) / 3.0;
            // Nothing behind the jaw's ends (the ears).
            if x.z < p(0).z.min(p(16).z) - 0.05 * iod {
                return -1;
            }
            let mut best = (-1i32, max_d);
            for (r, (_, pts)) in seeds.iter().enumerate() {
                for q in pts {
                    let d = x.distance(*q);
                    if d < best.1 {
                        best = (r as i32, d);
                    }
                }
            }
            best.0
        })
        .collect();

    let names: Vec<String> = seeds.iter().map(|(n, _)| n.to_string()).collect();
    // The training poses: the bundled morph targets.
    let poses = io::read_glb_morph_targets(dir.join("ict_face_expressions.glb"), &io::Limits::default())?.deltas;
    let topo = Topo::new(&mesh);
    // 1. Anatomical regions, cleaned to discs (what cleaning drops is left out of the face).
    clean(&topo, &mut label, names.len(), None);
    // 2. Each subdivided into parts of about `PART` vertices (farthest-point seeds over its
    // triangle centroids, nearest seed), cleaned again within the anatomical region.
    let mut sub = vec![-1i32; nt];
    let mut parent: Vec<i32> = Vec::new();
    let mut sub_names: Vec<String> = Vec::new();
    for (r, name) in names.iter().enumerate() {
        let tris: Vec<usize> = (0..nt).filter(|&f| label[f] == r as i32).collect();
        let mut vs: Vec<u32> = tris.iter().flat_map(|&f| mesh.triangles[f]).collect();
        vs.sort_unstable();
        vs.dedup();
        let k = vs.len().div_ceil(PART).max(1);
        let cent: Vec<DVec3> = tris.iter().map(|&f| mesh.corners(f).iter().sum::<DVec3>() / 3.0).collect();
        let sd: Vec<DVec3> = fr_core::spatial::farthest_point_sample(&cent, k).into_iter().map(|i| cent[i as usize]).collect();
        let base = sub_names.len() as i32;
        for (i, &f) in tris.iter().enumerate() {
            let j = (0..sd.len()).min_by(|&a, &b| sd[a].distance(cent[i]).total_cmp(&sd[b].distance(cent[i]))).unwrap_or(0);
            sub[f] = base + j as i32;
        }
        for j in 0..sd.len() {
            sub_names.push(if sd.len() == 1 { name.clone() } else { format!("{name}.{}", j + 1) });
            parent.push(r as i32);
        }
    }
    let mut label = sub;
    clean(&topo, &mut label, sub_names.len(), Some(&parent));
    let names = sub_names;

    // Loops.
    let mut regions = Vec::new();
    for (r, name) in names.iter().enumerate() {
        let r = r as i32;
        if !label.contains(&r) {
            continue;
        }
        let mut next: HashMap<u32, u32> = HashMap::new();
        for (f, t) in mesh.triangles.iter().enumerate() {
            if label[f] != r {
                continue;
            }
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let twin = topo.twin(a, b);
                if twin.is_none_or(|g| label[g] != r) && next.insert(a, b).is_some() {
                    return Err(format!("region {name}: pinch vertex {a} left after cleaning").into());
                }
            }
        }
        let Some(&start) = next.keys().min() else {
            return Err(format!("region {name} is empty").into());
        };
        let mut lp = vec![start];
        let mut cur = next[&start];
        while cur != start {
            lp.push(cur);
            cur = *next.get(&cur).ok_or_else(|| format!("region {name}: open boundary at {cur}"))?;
            if lp.len() > next.len() {
                return Err(format!("region {name}: boundary does not close").into());
            }
        }
        if lp.len() != next.len() {
            return Err(format!("region {name}: {} boundary edges in more than one loop (a hole?)", next.len()).into());
        }
        let on_loop: std::collections::HashSet<u32> = lp.iter().copied().collect();
        let mut interior: Vec<u32> =
            mesh.triangles.iter().enumerate().filter(|(f, _)| label[*f] == r).flat_map(|(_, t)| t.iter().copied()).filter(|v| !on_loop.contains(v)).collect();
        interior.sort_unstable();
        interior.dedup();
        regions.push(RegionSpec { name: name.to_string(), boundary: lp, interior: Some(interior) });
    }
    let file = RegionFile {
        description: Some(
            "ICT face regions generated by `cargo run -p fr-core --example ict_regions` from the neutral mesh and its iBUG landmarks (nearest landmark-seed labelling, cleaned to discs). Loops counter-clockwise seen from the front.".into(),
        ),
        regions,
    };
    let set = RegionSet::new(&mesh, &file, "generated regions")?;
    for r in set.report() {
        println!(
            "{:12} loop {:4}  interior {:5}  negative-weight vertices {:4}  min weight {:+.3}  outside projection {}",
            r.name, r.mvc.boundary_vertices, r.mvc.interior_vertices, r.mvc.negative_weight_vertices, r.mvc.min_weight, r.mvc.outside_projection
        );
    }
    println!("{} regions, {} boundary vertices, {} face vertices of {}", set.regions.len(), set.boundary.len(), set.face.len(), mesh.positions.len());
    let rep = set.report();
    println!(
        "MVC: {} interior vertices, {} with a negative weight (smallest {:+.3}), {} projecting outside their loop",
        rep.iter().map(|r| r.mvc.interior_vertices).sum::<usize>(),
        rep.iter().map(|r| r.mvc.negative_weight_vertices).sum::<usize>(),
        rep.iter().map(|r| r.mvc.min_weight).fold(f64::INFINITY, f64::min),
        rep.iter().map(|r| r.mvc.outside_projection).sum::<usize>()
    );
    io::write_regions(dir.join("regions.json"), &file)?;

    // Markers: landmarks on the moving features, plus the centres of cheeks and forehead.
    // Markers: greedy selection over the training poses (see `greedy_markers`), each named after
    // the anatomical region it lies in.
    let chosen = greedy_markers(&mesh, &set, &poses, MARKERS);
    let mut markers: Vec<Marker> = Vec::new();
    for v in chosen {
        let region = set
            .regions
            .iter()
            .find(|r| r.mvc.interior.contains(&v))
            .or_else(|| set.regions.iter().find(|r| r.mvc.boundary.contains(&v)))
            .map_or("face", |r| r.name.split('.').next().unwrap_or("face"));
        let k = markers.iter().filter(|m| m.name.rsplit_once('_').map(|(a, _)| a) == Some(region)).count() + 1;
        markers.push(Marker { name: format!("{region}_{k}"), vertex: v });
    }
    io::write_markers(dir.join("markers.json"), &markers)?;
    println!("{} markers", markers.len());

    if let Some(png) = args.get(1) {
        preview(&mesh, &label, &markers, png)?;
    }
    evaluate(&mesh, &dir, &set, &markers)?;
    Ok(())
}

/// Prints the marker-training figures of the issue's two protocols (train on the 53 poses, test
/// on the clip; clip first half → second half), and the per-region MVC floor.
fn evaluate(mesh: &fr_core::Mesh, dir: &std::path::Path, set: &RegionSet, markers: &[Marker]) -> Result<(), Box<dyn std::error::Error>> {
    use fr_core::animation::{self, TrainParams};
    let glb = dir.join("ict_face_expressions.glb");
    if !glb.exists() {
        return Ok(());
    }
    let ms = io::read_glb_morph_targets(&glb, &io::Limits::default())?;
    let Some(a) = ms.animation.as_ref() else { return Ok(()) };
    let clip = animation::animation_displacements(&ms.deltas, a)?;
    let (h1, h2) = clip.split_at(clip.len() / 2);
    let floor_of = |frames: &[Vec<DVec3>]| {
        let p: Vec<Vec<DVec3>> =
            frames.iter().map(|fr| set.displacements_from_boundary(&set.boundary.iter().map(|&b| fr[b as usize]).collect::<Vec<_>>())).collect();
        animation::face_error(&set.face, &p, frames).relative
    };
    println!("training poses: MVC floor {:.1} %", 100.0 * floor_of(&ms.deltas));
    for (name, tr, te, fold_layout) in
        [("53 poses -> clip", &ms.deltas[..], &clip[..], animation::FoldLayout::Interleaved), ("clip half 1 -> half 2", h1, h2, animation::FoldLayout::Blocks)]
    {
        let rig = animation::train(mesh, "ict", set, markers, tr, te, &TrainParams { fold_layout, ..Default::default() })?;
        let t = &rig.training;
        let pc = |e: Option<animation::FaceError>| 100.0 * e.map_or(f64::NAN, |e| e.relative);
        println!(
            "{name}: seed {:.1} %  ridge {:.1} % (lambda_rel {:e})  MVC floor {:.1} %",
            pc(t.seed_test),
            pc(t.ridge_test),
            t.ridge_lambda_rel,
            pc(t.mvc_floor_test)
        );
        let best = t.cross_validation.iter().map(|c| c.cv_relative).fold(f64::INFINITY, f64::min);
        println!(
            "  ridge cross-validation error {:.1} %, training error seed {:.1} % ridge {:.1} %",
            100.0 * best,
            100.0 * t.seed_train.relative,
            100.0 * t.ridge_train.relative
        );
    }
    // Per-region floor on the clip.
    let p: Vec<Vec<DVec3>> = clip.iter().map(|fr| set.displacements_from_boundary(&set.boundary.iter().map(|&b| fr[b as usize]).collect::<Vec<_>>())).collect();
    let all = animation::face_error(&set.face, &p, &clip);
    let total = all.mean_abs * set.face.len() as f64;
    for r in &set.regions {
        let e = animation::face_error(&r.mvc.interior, &p, &clip);
        println!(
            "  floor {:14} {:5.1} %  (mean displacement {:.4}, share of the face's error {:.1} %)",
            r.name,
            100.0 * e.relative,
            e.mean_displacement_abs,
            100.0 * e.mean_abs * r.mvc.interior.len() as f64 / total
        );
    }
    Ok(())
}

/// Triangle adjacency of a mesh: fr-core's edges, each triangle's neighbour across each side,
/// the triangles around each vertex.
struct Topo {
    edges: Edges,
    /// Neighbour across each edge of each triangle.
    nbrs: Vec<Vec<Option<usize>>>,
    /// Triangles around each vertex.
    vtris: Vec<Vec<usize>>,
    triangles: Vec<[u32; 3]>,
}

impl Topo {
    fn new(mesh: &fr_core::Mesh) -> Topo {
        let edges = Edges::new(mesh.positions.len(), &mesh.triangles);
        let mut vtris: Vec<Vec<usize>> = vec![Vec::new(); mesh.positions.len()];
        for (f, t) in mesh.triangles.iter().enumerate() {
            for &v in t {
                vtris[v as usize].push(f);
            }
        }
        let mut topo = Topo { edges, nbrs: Vec::new(), vtris, triangles: mesh.triangles.clone() };
        topo.nbrs = mesh.triangles.iter().map(|t| (0..3).map(|k| topo.twin(t[k], t[(k + 1) % 3])).collect()).collect();
        topo
    }

    /// The triangle across side `a → b`: the highest one running along `b → a`.
    fn twin(&self, a: u32, b: u32) -> Option<usize> {
        self.edges.faces_along(&self.triangles, b, a).last().map(|f| f as usize)
    }
}

/// Cleans every label 0..n to a topological disc: keeps its largest edge-connected piece, fills
/// enclosed holes, resolves pinch vertices by keeping the largest fan. What is dropped becomes
/// -1, or, with `parent` (label → group), joins the neighbouring label of the same group it
/// shares most edges with.
fn clean(topo: &Topo, label: &mut [i32], n: usize, parent: Option<&[i32]>) {
    let nt = label.len();
    let nbrs = &topo.nbrs;
    let drop = |label: &mut [i32], fs: &[usize], r: i32| {
        for &f in fs {
            label[f] = -1;
        }
        let Some(parent) = parent else { return };
        // Reassign, repeatedly, from neighbours of the same group (not r).
        let mut left: Vec<usize> = fs.to_vec();
        while !left.is_empty() {
            let mut next = Vec::new();
            let before = left.len();
            for &f in &left {
                let mut count: Vec<(i32, usize)> = Vec::new();
                for g in nbrs[f].iter().flatten() {
                    let l = label[*g];
                    if l >= 0 && l != r && parent[l as usize] == parent[r as usize] {
                        match count.iter_mut().find(|c| c.0 == l) {
                            Some(c) => c.1 += 1,
                            None => count.push((l, 1)),
                        }
                    }
                }
                match count.iter().max_by_key(|c| (c.1, -c.0)) {
                    Some(&(l, _)) => label[f] = l,
                    None => next.push(f),
                }
            }
            if next.len() == before {
                break;
            }
            left = next;
        }
    };
    for _round in 0..30 {
        let mut changed = false;
        for r in 0..n as i32 {
            // 1. Largest connected piece.
            let comps = components(nt, |f| label[f] == r, nbrs);
            if comps.len() > 1 {
                let keep = comps.iter().enumerate().max_by_key(|(i, c)| (c.len(), usize::MAX - i)).map(|(i, _)| i).unwrap_or(0);
                for (i, c) in comps.iter().enumerate() {
                    if i != keep {
                        drop(label, c, r);
                        changed = true;
                    }
                }
            }
            // 2. Enclosed holes (pieces of other triangles not touching the mesh border).
            let holes = components(nt, |f| label[f] != r, nbrs);
            for c in holes {
                let touches_border = c.iter().any(|&f| nbrs[f].iter().any(Option::is_none));
                if !touches_border && c.len() < nt / 2 {
                    for &f in &c {
                        label[f] = r;
                    }
                    changed = true;
                }
            }
            // 3. Pinch vertices: more than one fan of r's triangles around a vertex.
            for v in 0..topo.vtris.len() {
                let fans = fans_at(v as u32, &topo.vtris[v], topo, label, r);
                if fans.len() > 1 {
                    let keep = fans.iter().enumerate().max_by_key(|(i, f)| (f.len(), usize::MAX - i)).map(|(i, _)| i).unwrap_or(0);
                    for (i, fan) in fans.iter().enumerate() {
                        if i != keep {
                            drop(label, fan, r);
                            changed = true;
                        }
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
}

/// Edge-connected components of the triangles where `inside` holds (deterministic order).
fn components(nt: usize, inside: impl Fn(usize) -> bool, nbrs: &[Vec<Option<usize>>]) -> Vec<Vec<usize>> {
    let mut seen = vec![false; nt];
    let mut out = Vec::new();
    for s in 0..nt {
        if seen[s] || !inside(s) {
            continue;
        }
        let mut c = Vec::new();
        let mut stack = vec![s];
        seen[s] = true;
        while let Some(f) = stack.pop() {
            c.push(f);
            for g in nbrs[f].iter().flatten() {
                if !seen[*g] && inside(*g) {
                    seen[*g] = true;
                    stack.push(*g);
                }
            }
        }
        c.sort_unstable();
        out.push(c);
    }
    out
}

/// Fans of label-`r` triangles around vertex `v` (groups connected through edges at `v`).
fn fans_at(v: u32, tris: &[usize], topo: &Topo, label: &[i32], r: i32) -> Vec<Vec<usize>> {
    let mine: Vec<usize> = tris.iter().copied().filter(|&f| label[f] == r).collect();
    let mut seen: Vec<bool> = vec![false; mine.len()];
    let mut fans = Vec::new();
    for s in 0..mine.len() {
        if seen[s] {
            continue;
        }
        let mut fan = vec![];
        let mut stack = vec![s];
        seen[s] = true;
        while let Some(i) = stack.pop() {
            let f = mine[i];
            fan.push(f);
            let t = topo.triangles[f];
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a != v && b != v {
                    continue;
                }
                if let Some(g) = topo.twin(a, b)
                    && let Some(j) = mine.iter().position(|&x| x == g)
                    && !seen[j]
                {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        fans.push(fan);
    }
    fans
}

/// Front-view picture of the labels (orthographic x–y), for checking by eye.
fn preview(mesh: &fr_core::Mesh, label: &[i32], markers: &[Marker], path: &str) -> Result<(), Box<dyn std::error::Error>> {
    let b = mesh.bounds();
    let (w, h) = (600u32, 900u32);
    let s = (w as f64 / (b.max.x - b.min.x)).min(h as f64 / (b.max.y - b.min.y));
    let mut img = image::RgbaImage::from_pixel(w, h, image::Rgba([255, 255, 255, 255]));
    let mut depth = vec![f64::NEG_INFINITY; (w * h) as usize];
    let normals = mesh.face_normals();
    for (f, t) in mesh.triangles.iter().enumerate() {
        let q: Vec<(f64, f64, f64)> = t
            .iter()
            .map(|&v| {
                let p = mesh.positions[v as usize];
                ((p.x - b.min.x) * s, (b.max.y - p.y) * s, p.z)
            })
            .collect();
        let col = if label[f] < 0 {
            [200u8, 200, 200]
        } else {
            let k = label[f] as u32;
            [((k * 97) % 200 + 40) as u8, ((k * 57 + 80) % 200 + 40) as u8, ((k * 151 + 20) % 200 + 40) as u8]
        };
        let shade = normals[f].z.abs() * 0.6 + 0.4;
        let (x0, x1) =
            (q.iter().map(|a| a.0).fold(f64::INFINITY, f64::min).max(0.0) as u32, q.iter().map(|a| a.0).fold(0.0, f64::max).min(w as f64 - 1.0) as u32);
        let (y0, y1) =
            (q.iter().map(|a| a.1).fold(f64::INFINITY, f64::min).max(0.0) as u32, q.iter().map(|a| a.1).fold(0.0, f64::max).min(h as f64 - 1.0) as u32);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let e = |a: (f64, f64, f64), b: (f64, f64, f64)| (b.0 - a.0) * (py - a.1) - (b.1 - a.1) * (px - a.0);
                let (w0, w1, w2) = (e(q[1], q[2]), e(q[2], q[0]), e(q[0], q[1]));
                let area = w0 + w1 + w2;
                if area == 0.0 || !((w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0) || (w0 <= 0.0 && w1 <= 0.0 && w2 <= 0.0)) {
                    continue;
                }
                let z = (w0 * q[0].2 + w1 * q[1].2 + w2 * q[2].2) / area;
                let i = (y * w + x) as usize;
                if z > depth[i] {
                    depth[i] = z;
                    img.put_pixel(x, y, image::Rgba([(col[0] as f64 * shade) as u8, (col[1] as f64 * shade) as u8, (col[2] as f64 * shade) as u8, 255]));
                }
            }
        }
    }
    for m in markers {
        let p = mesh.positions[m.vertex as usize];
        let (x, y) = (((p.x - b.min.x) * s) as i64, ((b.max.y - p.y) * s) as i64);
        for dy in -3..=3 {
            for dx in -3..=3 {
                let (px, py) = (x + dx, y + dy);
                if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                    img.put_pixel(px as u32, py as u32, image::Rgba([0, 0, 0, 255]));
                }
            }
        }
    }
    io::save_png(path, &img)?;
    Ok(())
}

/// Greedy forward selection of `k` marker vertices: each step adds the candidate that minimises
/// the 5-fold (interleaved, as training does) cross-validated squared boundary error of the ridge
/// map markers → boundary over the training poses, at the best λ of a small grid (relative to
/// tr(U Uᵀ)/3M, as training). Candidates: a farthest-point sample of 600 front-facing face
/// vertices (normal z > 0.3). Squared errors are computed in the boundary's principal
/// coordinates (Y = Σ Qᵀ of the boundary matrix V's SVD), which preserves them.
fn greedy_markers(mesh: &fr_core::Mesh, set: &RegionSet, poses: &[Vec<DVec3>], k: usize) -> Vec<u32> {
    use nalgebra::DMatrix;
    let f = poses.len();
    let normals = mesh.vertex_normals();
    let front: Vec<u32> = set.face.iter().copied().filter(|&v| normals[v as usize].z > 0.3).collect();
    let pts: Vec<DVec3> = front.iter().map(|&v| mesh.positions[v as usize]).collect();
    let cand: Vec<u32> = fr_core::spatial::farthest_point_sample(&pts, 600).into_iter().map(|i| front[i as usize]).collect();
    // Boundary targets in reduced coordinates Y = Σ Qᵀ (squared errors preserved).
    let mut v = DMatrix::<f64>::zeros(3 * set.boundary.len(), f);
    for (j, p) in poses.iter().enumerate() {
        for (i, &b) in set.boundary.iter().enumerate() {
            for c in 0..3 {
                v[(3 * i + c, j)] = p[b as usize][c];
            }
        }
    }
    let svd = v.svd(false, true);
    let y = DMatrix::from_diagonal(&svd.singular_values) * svd.v_t.unwrap();
    let folds: Vec<Vec<usize>> = (0..5).map(|q| (0..f).filter(|i| i % 5 == q).collect()).collect();
    let gram = |v: u32| -> DMatrix<f64> {
        let mut g = DMatrix::<f64>::zeros(f, f);
        for a in 0..f {
            for b in 0..f {
                g[(a, b)] = poses[a][v as usize].dot(poses[b][v as usize]);
            }
        }
        g
    };
    let grams: Vec<DMatrix<f64>> = cand.iter().map(|&c| gram(c)).collect();
    let score = |kmat: &DMatrix<f64>, m: usize| -> f64 {
        let scale = kmat.trace() / (3 * m) as f64;
        let mut best = f64::INFINITY;
        for rel in [1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0] {
            let lam = rel * scale;
            let mut e = 0.0;
            for te in &folds {
                let tr: Vec<usize> = (0..f).filter(|i| !te.contains(i)).collect();
                let mut ktr = kmat.select_rows(&tr).select_columns(&tr);
                for i in 0..tr.len() {
                    ktr[(i, i)] += lam;
                }
                let kte = kmat.select_rows(&tr).select_columns(te);
                let Some(ch) = ktr.cholesky() else { return f64::INFINITY };
                let pred = y.select_columns(&tr) * ch.solve(&kte);
                e += (pred - y.select_columns(te)).norm_squared();
            }
            best = best.min(e);
        }
        best
    };
    let mut chosen: Vec<usize> = Vec::new();
    let mut kmat = DMatrix::<f64>::zeros(f, f);
    for step in 0..k {
        let (bi, bs) =
            (0..cand.len()).filter(|i| !chosen.contains(i)).map(|i| (i, score(&(&kmat + &grams[i]), step + 1))).min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
        chosen.push(bi);
        kmat += &grams[bi];
        eprintln!("greedy marker {step}: vertex {} cv {:.4}", cand[bi], bs / y.norm_squared());
    }
    chosen.into_iter().map(|i| cand[i]).collect()
}
