//! Playback of a retargeted animation (`fr retarget --out DIR/NAME.glb`): the GLB's morph targets
//! and their weights animation, applied to the fitted mesh,
//!
//! ```text
//! x_i(t) = fitted_i + Σ_k w_k(t) δ_ki        w(t): linear between the key times
//! ```
//!
//! (the GLB's own rest positions are the fitted mesh it was retargeted onto; applying the deltas
//! to the current fitted mesh previews the animation on a corrected fit too).

use std::path::{Path, PathBuf};

use fr_core::io::MorphAnimation;
use glam::DVec3;

/// A loaded animation.
#[derive(Debug, Clone)]
pub struct Animation {
    /// The GLB it came from.
    pub path: PathBuf,
    /// Morph target names.
    pub names: Vec<String>,
    /// `deltas[target][vertex]`.
    deltas: Vec<Vec<DVec3>>,
    /// Key times and weights.
    pub clip: MorphAnimation,
}

impl Animation {
    /// From morph targets and a clip (the deltas must all have one entry per fitted vertex, the
    /// clip one weight per target per key and at least one key).
    pub fn new(path: PathBuf, names: Vec<String>, deltas: Vec<Vec<DVec3>>, clip: MorphAnimation) -> Result<Animation, String> {
        let what = path.display();
        if clip.times.is_empty() || clip.times.len() != clip.weights.len() {
            return Err(format!("{what}: animation `{}` has {} key times for {} weight keys", clip.name, clip.times.len(), clip.weights.len()));
        }
        if let Some(w) = clip.weights.iter().find(|w| w.len() != deltas.len()) {
            return Err(format!("{what}: animation `{}` has {} weights per key for {} morph targets", clip.name, w.len(), deltas.len()));
        }
        if clip.times.windows(2).any(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater)) || clip.times.iter().any(|t| !t.is_finite()) {
            return Err(format!("{what}: animation `{}` key times are not finite and increasing", clip.name));
        }
        Ok(Animation { path, names, deltas, clip })
    }

    /// Length of the clip in seconds (last key time; the first key may be after 0).
    pub fn duration(&self) -> f64 {
        self.clip.times.last().copied().unwrap_or(0.0).max(0.0)
    }

    /// Number of morph targets.
    pub fn targets(&self) -> usize {
        self.deltas.len()
    }

    /// Weights at time `t`: the first / last key outside the clip, linear in between.
    pub fn weights(&self, t: f64) -> Vec<f64> {
        let (times, w) = (&self.clip.times, &self.clip.weights);
        let k = times.partition_point(|&x| x <= t);
        if k == 0 {
            return w[0].clone();
        }
        if k == times.len() {
            return w[k - 1].clone();
        }
        let f = (t - times[k - 1]) / (times[k] - times[k - 1]);
        w[k - 1].iter().zip(&w[k]).map(|(a, b)| a + f * (b - a)).collect()
    }

    /// The posed positions `x(t)` of `rest` (the fitted mesh; as many vertices as the deltas).
    pub fn pose(&self, rest: &[DVec3], t: f64) -> Vec<DVec3> {
        let mut out = rest.to_vec();
        for (d, &wk) in self.deltas.iter().zip(&self.weights(t)) {
            if wk != 0.0 {
                for (o, &x) in out.iter_mut().zip(d) {
                    *o += wk * x;
                }
            }
        }
        out
    }
}

/// The first GLB in `dir` (by name; `registered.glb` excluded) with morph targets and an
/// animation on `vertices` vertices. `Ok(None)` when there is none; `Err` (a warning for the
/// window) when a GLB with an animation does not fit the fitted mesh or is corrupt.
pub fn find(dir: &Path, vertices: usize) -> Result<Option<Animation>, String> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(None) };
    let mut glbs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("glb")) && p.file_name().is_some_and(|n| n != "registered.glb"))
        .collect();
    glbs.sort();
    let mut problems = Vec::new();
    for p in glbs {
        let set = match fr_core::io::read_glb_morph_targets_default(&p) {
            Ok(s) => s,
            Err(e) => {
                problems.push(format!("animation not loaded: {e}"));
                continue;
            }
        };
        let Some(clip) = set.animation else { continue };
        if let Some(d) = set.deltas.iter().find(|d| d.len() != vertices) {
            problems.push(format!(
                "{}: its morph targets have {} vertices, the fitted mesh {}: not this registration's animation",
                p.display(),
                d.len(),
                vertices
            ));
            continue;
        }
        return Animation::new(p, set.names, set.deltas, clip).map(Some);
    }
    if problems.is_empty() { Ok(None) } else { Err(problems.join("; ")) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_interpolate_and_pose_adds_deltas() {
        let clip = MorphAnimation { name: "a".into(), times: vec![0.0, 1.0, 3.0], weights: vec![vec![0.0, 1.0], vec![1.0, 0.0], vec![0.0, 0.0]] };
        let a = Animation::new("x.glb".into(), vec!["p".into(), "q".into()], vec![vec![DVec3::X], vec![DVec3::Y]], clip).unwrap();
        assert_eq!(a.duration(), 3.0);
        assert_eq!(a.weights(0.5), vec![0.5, 0.5]);
        assert_eq!(a.weights(2.0), vec![0.5, 0.0]);
        assert_eq!(a.weights(-1.0), vec![0.0, 1.0]);
        assert_eq!(a.weights(9.0), vec![0.0, 0.0]);
        assert_eq!(a.pose(&[DVec3::Z], 0.5), vec![DVec3::new(0.5, 0.5, 1.0)]);
    }

    #[test]
    fn bad_clips_are_errors() {
        let clip = MorphAnimation { name: "a".into(), times: vec![1.0, 1.0], weights: vec![vec![0.0], vec![1.0]] };
        assert!(Animation::new("x.glb".into(), vec!["p".into()], vec![vec![DVec3::X]], clip).is_err());
        let clip = MorphAnimation { name: "a".into(), times: vec![0.0], weights: vec![vec![0.0, 1.0]] };
        assert!(Animation::new("x.glb".into(), vec!["p".into()], vec![vec![DVec3::X]], clip).is_err());
    }
}
