use glam::DVec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
fn main() {
    let m = fr_core::io::read_mesh("assets/lee_perry_smith/lee_perry_smith.obj", &Default::default()).unwrap();
    let tree = fr_core::spatial::PointTree::new(&m.positions);
    let qs: Vec<DVec3> = m.positions.iter().map(|p| *p + DVec3::splat(0.01)).collect();
    let t = std::time::Instant::now();
    let mut s = 0u64;
    for _ in 0..100 { for q in &qs { s += tree.nearest(*q).unwrap().0 as u64; } }
    let dt = t.elapsed().as_secs_f64();
    println!("f64: {:.0} ns/query ({s})", dt*1e9/(qs.len() as f64*100.0));
    let pts: Vec<[f32;3]> = m.positions.iter().map(|p| p.as_vec3().to_array()).collect();
    let t32: ImmutableKdTree<f32,3> = ImmutableKdTree::new_from_slice(&pts).unwrap();
    let q32: Vec<[f32;3]> = qs.iter().map(|p| p.as_vec3().to_array()).collect();
    let t = std::time::Instant::now();
    let mut s = 0u64;
    for _ in 0..100 { for q in &q32 { s += t32.query(q).nearest_one::<SquaredEuclidean<f32>>().execute().item as u64; } }
    let dt = t.elapsed().as_secs_f64();
    println!("f32: {:.0} ns/query ({s})", dt*1e9/(qs.len() as f64*100.0));
    let bvh = fr_core::bvh::Bvh::from_mesh(&m);
    let t = std::time::Instant::now();
    let mut s = 0u64;
    for _ in 0..100 { for q in &qs { s += bvh.closest_point(*q, f64::INFINITY).unwrap().triangle as u64; } }
    let dt = t.elapsed().as_secs_f64();
    println!("bvh closest: {:.0} ns/query ({s})", dt*1e9/(qs.len() as f64*100.0));
}
