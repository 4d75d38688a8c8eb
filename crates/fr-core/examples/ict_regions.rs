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
//! Method: every region has seed points built from landmarks (brow points, lid points, lip
//! points, points between landmarks for the cheeks and forehead, …). Each triangle takes the
//! label of the nearest seed (3-D distance from its centroid), or none beyond 0.6 × the outer-eye
//! distance (IOD), which leaves the ears, neck and back of the head out. Each region is then
//! cleaned until it is a topological disc: only its largest edge-connected piece is kept,
//! enclosed holes are filled, and "pinch" vertices (where the region touches itself at a vertex)
//! are resolved by dropping the smaller fans. The boundary loop is the region's boundary edge
//! cycle (counter-clockwise seen from outside; eye and mouth openings become parts of the lid
//! and lip loops), and the interior its other vertices. The result is validated by
//! `fr_core::animation::RegionSet::new` before it is written.

use std::collections::HashMap;
use std::path::PathBuf;

use fr_core::animation::RegionSet;
use fr_core::io::{self, Marker, RegionFile, RegionSpec};
use glam::DVec3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(args.first().map(String::as_str).unwrap_or("assets/ict_face"));
    let mesh = io::read_mesh(dir.join("ict_face_neutral.obj"), &io::Limits::default())?;
    let lms = io::read_source_landmarks(dir.join("landmarks.json"))?;
    let lm: HashMap<usize, DVec3> =
        lms.iter().filter_map(|l| l.name.strip_prefix("ibug_").and_then(|s| s.parse().ok()).map(|k: usize| (k, mesh.positions[l.vertex as usize]))).collect();
    let lv: HashMap<usize, u32> = lms.iter().filter_map(|l| l.name.strip_prefix("ibug_").and_then(|s| s.parse().ok()).map(|k: usize| (k, l.vertex))).collect();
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

    // Triangle adjacency across edges.
    let mut half: HashMap<(u32, u32), usize> = HashMap::new();
    for (f, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            half.insert((t[k], t[(k + 1) % 3]), f);
        }
    }
    let nbr = |f: usize| -> Vec<Option<usize>> {
        let t = mesh.triangles[f];
        (0..3).map(|k| half.get(&(t[(k + 1) % 3], t[k])).copied()).collect()
    };
    let nbrs: Vec<Vec<Option<usize>>> = (0..nt).map(nbr).collect();
    let mut vtris: Vec<Vec<usize>> = vec![Vec::new(); mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            vtris[v as usize].push(f);
        }
    }

    for _round in 0..20 {
        let mut changed = false;
        for r in 0..seeds.len() as i32 {
            // 1. Largest connected piece.
            let comps = components(nt, |f| label[f] == r, &nbrs);
            if comps.len() > 1 {
                let keep = comps.iter().enumerate().max_by_key(|(i, c)| (c.len(), usize::MAX - i)).map(|(i, _)| i).unwrap_or(0);
                for (i, c) in comps.iter().enumerate() {
                    if i != keep {
                        for &f in c {
                            label[f] = -1;
                        }
                        changed = true;
                    }
                }
            }
            // 2. Enclosed holes (pieces of other triangles not touching the mesh border).
            let holes = components(nt, |f| label[f] != r, &nbrs);
            for c in holes {
                let touches_border = c.iter().any(|&f| nbrs[f].iter().any(Option::is_none));
                let outside_neighbour = c.iter().any(|&f| nbrs[f].iter().flatten().any(|&g| label[g] != r && !c.contains(&g)));
                if !touches_border && !outside_neighbour && c.len() < nt / 2 {
                    for &f in &c {
                        label[f] = r;
                    }
                    changed = true;
                }
            }
            // 3. Pinch vertices: more than one fan of r's triangles around a vertex.
            for v in 0..mesh.positions.len() {
                let fans = fans_at(v as u32, &vtris[v], &mesh.triangles, &label, r, &half);
                if fans.len() > 1 {
                    let keep = fans.iter().enumerate().max_by_key(|(i, f)| (f.len(), usize::MAX - i)).map(|(i, _)| i).unwrap_or(0);
                    for (i, fan) in fans.iter().enumerate() {
                        if i != keep {
                            for &f in fan {
                                label[f] = -1;
                            }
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

    // Loops.
    let mut regions = Vec::new();
    for (r, (name, _)) in seeds.iter().enumerate() {
        let r = r as i32;
        let mut next: HashMap<u32, u32> = HashMap::new();
        for (f, t) in mesh.triangles.iter().enumerate() {
            if label[f] != r {
                continue;
            }
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let twin = half.get(&(b, a)).copied();
                if twin.is_none_or(|g| label[g] != r) {
                    if next.insert(a, b).is_some() {
                        return Err(format!("region {name}: pinch vertex {a} left after cleaning").into());
                    }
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
    io::write_regions(dir.join("regions.json"), &file)?;

    // Markers: landmarks on the moving features, plus the centres of cheeks and forehead.
    let mut markers: Vec<Marker> = [
        ("brow_r", 19),
        ("brow_l", 24),
        ("upper_lid_r", 37),
        ("upper_lid_l", 44),
        ("lower_lid_r", 41),
        ("lower_lid_l", 46),
        ("nose_tip", 30),
        ("mouth_corner_r", 48),
        ("mouth_corner_l", 54),
        ("upper_lip", 51),
        ("lower_lip", 57),
        ("upper_lip_inner", 62),
        ("lower_lip_inner", 66),
        ("chin", 8),
        ("jaw_r", 4),
        ("jaw_l", 12),
    ]
    .iter()
    .map(|&(n, k)| Marker { name: n.to_string(), vertex: lv[&k] })
    .collect();
    for name in ["cheek_r", "cheek_l", "forehead"] {
        let Some(r) = set.regions.iter().find(|r| r.name == name) else { continue };
        let c = r.mvc.interior.iter().map(|&v| mesh.positions[v as usize]).sum::<DVec3>() / r.mvc.interior.len().max(1) as f64;
        if let Some(&v) = r.mvc.interior.iter().min_by(|&&a, &&b| mesh.positions[a as usize].distance(c).total_cmp(&mesh.positions[b as usize].distance(c))) {
            markers.push(Marker { name: name.to_string(), vertex: v });
        }
    }
    io::write_markers(dir.join("markers.json"), &markers)?;
    println!("{} markers", markers.len());

    if let Some(png) = args.get(1) {
        preview(&mesh, &label, png)?;
    }
    Ok(())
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
fn fans_at(v: u32, tris: &[usize], triangles: &[[u32; 3]], label: &[i32], r: i32, half: &HashMap<(u32, u32), usize>) -> Vec<Vec<usize>> {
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
            let t = triangles[f];
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a != v && b != v {
                    continue;
                }
                if let Some(&g) = half.get(&(b, a)) {
                    if let Some(j) = mine.iter().position(|&x| x == g) {
                        if !seen[j] {
                            seen[j] = true;
                            stack.push(j);
                        }
                    }
                }
            }
        }
        fans.push(fan);
    }
    fans
}

/// Front-view picture of the labels (orthographic x–y), for checking by eye.
fn preview(mesh: &fr_core::Mesh, label: &[i32], path: &str) -> Result<(), Box<dyn std::error::Error>> {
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
    io::save_png(path, &img)?;
    Ok(())
}
