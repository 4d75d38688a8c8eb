//! [`Tps::warp_f32`]: the warp with the kernel sum in `f32`, for the benchmarks (cargo feature
//! `bench-api`; always in this crate's tests). Registration uses the bit-exact `f64`
//! [`Tps::warp`]; see the module docs of [`crate::tps`] for this path's precision.

use glam::DVec3;
use rayon::prelude::*;

use super::Tps;
use crate::cpu::{Isa, isa};

/// Points per lane block of [`Tps::warp_f32`] (two AVX-512 `f32` vectors).
const LANES32: usize = 32;

/// Centers (`c*`, relative to `origin`, their centroid) and weights (`w*`) in `f32`, by coordinate.
struct Soa32 {
    origin: DVec3,
    c: [Vec<f32>; 3],
    w: [Vec<f32>; 3],
}

impl Soa32 {
    fn new(centers: &[DVec3], weights: &[DVec3]) -> Soa32 {
        let origin = centers.iter().copied().sum::<DVec3>() / centers.len().max(1) as f64;
        Soa32 {
            origin,
            c: [0, 1, 2].map(|k| centers.iter().map(|p| (p[k] - origin[k]) as f32).collect()),
            w: [0, 1, 2].map(|k| weights.iter().map(|w| w[k] as f32).collect()),
        }
    }
}

/// `block_f64` in `f32` (coordinates relative to the centers' centroid).
#[inline(always)]
fn block_f32(soa: &Soa32, p: &[[f32; LANES32]; 3], acc: &mut [[f32; LANES32]; 3]) {
    let [cx, cy, cz] = &soa.c;
    let [wx, wy, wz] = &soa.w;
    let n = cx.len().min(cy.len()).min(cz.len()).min(wx.len()).min(wy.len()).min(wz.len());
    let [ax, ay, az] = acc;
    for i in 0..n {
        let (cx, cy, cz, wx, wy, wz) = (cx[i], cy[i], cz[i], wx[i], wy[i], wz[i]);
        for l in 0..LANES32 {
            let dx = p[0][l] - cx;
            let dy = p[1][l] - cy;
            let dz = p[2][l] - cz;
            let r = (dx * dx + dy * dy + dz * dz).sqrt();
            ax[l] += wx * r;
            ay[l] += wy * r;
            az[l] += wz * r;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd32 {
    use super::*;
    // SAFETY (both): callers check the features with `is_x86_feature_detected!` first.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn f32_avx512(soa: &Soa32, p: &[[f32; LANES32]; 3], acc: &mut [[f32; LANES32]; 3]) {
        block_f32(soa, p, acc)
    }
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn f32_avx2(soa: &Soa32, p: &[[f32; LANES32]; 3], acc: &mut [[f32; LANES32]; 3]) {
        block_f32(soa, p, acc)
    }
}

fn run_block_f32(isa: Isa, soa: &Soa32, p: &[[f32; LANES32]; 3], acc: &mut [[f32; LANES32]; 3]) {
    match isa {
        // SAFETY: `isa()` detected the features.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { simd32::f32_avx512(soa, p, acc) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { simd32::f32_avx2(soa, p, acc) },
        _ => block_f32(soa, p, acc),
    }
}

impl Tps {
    /// Warps every point with the kernel sum in `f32` (affine part in `f64`): faster, not
    /// bit-identical to [`Tps::warp`]; see the module docs for its precision. Not used by
    /// registration.
    pub fn warp_f32(&self, points: &[DVec3]) -> Vec<DVec3> {
        let isa = isa();
        let soa = Soa32::new(&self.centers, &self.weights);
        let o = soa.origin;
        let mut out = vec![DVec3::ZERO; points.len()];
        out.par_chunks_mut(LANES32).zip(points.par_chunks(LANES32)).with_min_len(2).for_each(|(out, v)| {
            let mut p = [[0.0f32; LANES32]; 3];
            let mut acc = [[0.0f32; LANES32]; 3];
            for (l, q) in v.iter().enumerate() {
                for k in 0..3 {
                    p[k][l] = (q[k] - o[k]) as f32;
                }
            }
            run_block_f32(isa, &soa, &p, &mut acc);
            for (l, (q, w)) in v.iter().zip(out.iter_mut()).enumerate() {
                *w = *q + self.offset + self.linear * *q + DVec3::new(acc[0][l] as f64, acc[1][l] as f64, acc[2][l] as f64);
            }
        });
        out
    }
}
