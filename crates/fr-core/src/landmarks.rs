//! Landmark sets and the regional-ICP landmark search.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// A named landmark on the source mesh: a vertex id (0-based).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceLandmark {
    /// Landmark name, e.g. `"ibug_30"` or `"nose_tip"`.
    pub name: String,
    /// Vertex index into the source mesh.
    pub vertex: u32,
}

/// A named landmark position on the target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetLandmark {
    /// Landmark name (matches a source landmark's name).
    pub name: String,
    /// Position in target coordinates.
    pub position: [f64; 3],
    /// Target triangle the position lies on, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub triangle: Option<u32>,
    /// Barycentric coordinates in that triangle, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub barycentric: Option<[f64; 3]>,
}

impl TargetLandmark {
    /// Position as a vector.
    pub fn point(&self) -> DVec3 {
        DVec3::from_array(self.position)
    }
}

use rayon::prelude::*;

use crate::bvh::Bvh;
use crate::icp::{self, Cloud, IcpParams, IcpResult, IcpTarget};
use crate::rigid::Similarity;
use crate::spatial::PointTree;
use crate::{Error, Mesh, Result};

/// Checks a source landmark set against its mesh: non-empty, ids in range, no duplicate names
/// or vertices. `what` names the file in errors.
pub fn validate_source(landmarks: &[SourceLandmark], mesh: &Mesh, what: &str) -> Result<()> {
    if landmarks.is_empty() {
        return Err(Error::landmarks(what, "no landmarks"));
    }
    let n = mesh.positions.len();
    let mut names = std::collections::HashSet::new();
    let mut verts = std::collections::HashMap::new();
    for (i, l) in landmarks.iter().enumerate() {
        if l.vertex as usize >= n {
            return Err(Error::landmarks(what, format!("landmark {:?} uses vertex {}, but the source mesh has {n} vertices", l.name, l.vertex)));
        }
        if !names.insert(l.name.as_str()) {
            return Err(Error::landmarks(what, format!("landmark name {:?} appears twice", l.name)));
        }
        if let Some(j) = verts.insert(l.vertex, i) {
            return Err(Error::landmarks(what, format!("landmarks {:?} and {:?} are the same vertex {}", landmarks[j].name, l.name, l.vertex)));
        }
    }
    Ok(())
}

/// Parameters of the regional-ICP landmark search (the method's step 1).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LandmarkSearchParams {
    /// Region radii, largest first, relative to the *aligned source's* bounding-box diagonal
    /// (the region is a piece of the source face, so it scales with the face, not with the
    /// scan's extent). Default [0.25, 0.17, 0.11, 0.07].
    pub radii: Vec<f64>,
    /// ICP of each region (rigid; lengths relative to the target diagonal).
    /// Default: 30 iterations, transformation epsilon 1e-5, 10 % trimming, normals within 60°, pairs on the target's border
    /// dropped.
    pub icp: IcpParams,
    /// Regions with fewer source vertices than this stop shrinking. Default 30.
    pub min_region_vertices: usize,
    /// Larger regions are subsampled evenly (every k-th vertex in index order) to at most this
    /// many points for the ICP. Default 400 (on the bundled faces 1000 gave the same landmark errors at 2.4× the time).
    pub max_region_points: usize,
    /// Region radii of a second search from the source bent onto the first search's matches
    /// (a landmark TPS of the aligned source, regularised by `bend_regularization`): its
    /// regions then already have the target face's shape, so the rigid regional ICPs fit
    /// closer. Relative like `radii`; empty: one search only. Default [0.11, 0.07].
    pub second_radii: Vec<f64>,
    /// λ of that TPS, relative to the aligned source's diagonal. Default 0.01.
    pub bend_regularization: f64,
}

impl Default for LandmarkSearchParams {
    fn default() -> Self {
        LandmarkSearchParams {
            radii: vec![0.25, 0.17, 0.11, 0.07],
            icp: IcpParams {
                max_iterations: 30,
                transformation_epsilon: 1e-5,
                trim_fraction: 0.1,
                max_normal_angle: Some(60f64.to_radians()),
                reject_border: true,
                ..Default::default()
            },
            min_region_vertices: 30,
            max_region_points: 400,
            second_radii: vec![0.11, 0.07],
            bend_regularization: 0.01,
        }
    }
}

/// One landmark's match and how it was found.
#[derive(Debug, Clone, Serialize)]
pub struct LandmarkMatch {
    /// Landmark name.
    pub name: String,
    /// Source vertex.
    pub vertex: u32,
    /// The match on the target surface.
    pub target: TargetLandmark,
    /// Distance from the regionally aligned landmark to the target surface (target units).
    pub residual_abs: f64,
    /// RMSE of the last (smallest) regional ICP, target units.
    pub region_rmse_abs: f64,
    /// How far the match moved from the globally aligned landmark (target units).
    pub moved_abs: f64,
    /// Confidence in [0, 1]: the last ICP's fitness × 1 / (1 + (rmse / (1 % of the face))²).
    pub confidence: f64,
    /// Per region: radius used (abs), vertices in the region, the ICP's result.
    pub regions: Vec<RegionStep>,
    /// True when the position was given by the user rather than searched.
    pub given: bool,
    /// Where the landmark vertex ended after the whole registration (refined mode: the fitted
    /// vertex snapped to the target surface), which is what `landmarks_target.json` holds for
    /// searched landmarks; `None` until then.
    pub fitted: Option<TargetLandmark>,
}

/// The regional ICP of one landmark at `p` (aligned source frame): the transform that moves it
/// and the steps taken. `face` is the aligned source's diagonal; `src_tree` indexes `aligned`.
pub(crate) fn regional_fit(
    p: DVec3,
    aligned: &[DVec3],
    normals: &[DVec3],
    src_tree: &PointTree,
    face: f64,
    target: IcpTarget,
    params: &LandmarkSearchParams,
) -> Result<(Similarity, Vec<RegionStep>)> {
    let mut t = Similarity::IDENTITY;
    let mut regions = Vec::new();
    for &r in &params.radii {
        let radius = r * face;
        // The region follows the landmark as the regional transform moves it: select
        // around the landmark's rest position (regions are a property of the source).
        let mut idx = src_tree.within(p, radius);
        if idx.len() < params.min_region_vertices {
            break;
        }
        idx.sort_unstable();
        let n_region = idx.len();
        let step = n_region.div_ceil(params.max_region_points.max(1));
        let idx: Vec<u32> = idx.into_iter().step_by(step.max(1)).collect();
        let pts: Vec<DVec3> = idx.iter().map(|&i| aligned[i as usize]).collect();
        let nrm: Vec<DVec3> = idx.iter().map(|&i| normals[i as usize]).collect();
        let res = icp::icp(Cloud { points: &pts, normals: Some(&nrm), border: None }, target, t, &params.icp)?;
        t = res.target_from_source;
        regions.push(RegionStep { radius_abs: radius, vertices: n_region, icp: res });
    }
    Ok((t, regions))
}

/// One shrinking step of the regional ICP.
#[derive(Debug, Clone, Serialize)]
pub struct RegionStep {
    /// Region radius (target units).
    pub radius_abs: f64,
    /// Source vertices in the region.
    pub vertices: usize,
    /// The region's ICP.
    pub icp: IcpResult,
}

/// The scan as the landmark search sees it: the vertices its regional ICPs pair with (all of the
/// target's, or an even subset of a dense scan) and the surface its matches snap to.
#[derive(Clone, Copy)]
pub struct SearchTarget<'a> {
    /// k-d tree over the paired vertices.
    pub tree: &'a PointTree,
    /// Their unit normals.
    pub normals: &'a [DVec3],
    /// Whether each is on the target's border.
    pub border: &'a [bool],
    /// BVH over the target's triangles.
    pub bvh: &'a Bvh,
}

/// The method's landmark correspondence: for each source landmark, rigid-ICP a region of source
/// vertices around it against the target, shrinking the region step by step; the match is the
/// closest point on the target *surface* to the regionally aligned landmark. With
/// `second_radii`, the search runs again from the source bent onto the first matches.
///
/// `aligned` are the source positions under the initial alignment (target frame).
pub fn search(
    source: &Mesh,
    aligned: &[DVec3],
    landmarks: &[SourceLandmark],
    target: &SearchTarget,
    params: &LandmarkSearchParams,
) -> Result<Vec<LandmarkMatch>> {
    let first = search_once(source, aligned, landmarks, target, params)?;
    if params.second_radii.is_empty() || landmarks.len() < 4 {
        return Ok(first);
    }
    let from: Vec<DVec3> = landmarks.iter().map(|l| aligned[l.vertex as usize]).collect();
    let to: Vec<DVec3> = first.iter().map(|m| m.target.point()).collect();
    let face = crate::Aabb::from_points(aligned).diagonal();
    let Ok(bend) = crate::tps::Tps::fit(&from, &to, params.bend_regularization * face) else {
        return Ok(first);
    };
    let bent = bend.warp(aligned);
    let second = LandmarkSearchParams { radii: params.second_radii.clone(), second_radii: Vec::new(), ..params.clone() };
    let mut out = search_once(source, &bent, landmarks, target, &second)?;
    // Moves are reported from the globally aligned landmark; the first search's regions first.
    for (m, f) in out.iter_mut().zip(first) {
        m.moved_abs = m.target.point().distance(aligned[m.vertex as usize]);
        let mut regions = f.regions;
        regions.append(&mut m.regions);
        m.regions = regions;
    }
    Ok(out)
}

/// One regional search from `aligned` with `params.radii`.
fn search_once(
    source: &Mesh,
    aligned: &[DVec3],
    landmarks: &[SourceLandmark],
    target: &SearchTarget,
    params: &LandmarkSearchParams,
) -> Result<Vec<LandmarkMatch>> {
    let SearchTarget { tree, normals: target_normals, border: target_border, bvh } = *target;
    let normals = source.vertex_normals_at(aligned);
    let face = crate::Aabb::from_points(aligned).diagonal();
    let src_tree = PointTree::new(aligned);
    let target = IcpTarget { tree, normals: Some(target_normals), border: Some(target_border) };
    landmarks
        .par_iter()
        .map(|l| {
            let p = aligned[l.vertex as usize];
            let (t, regions) = regional_fit(p, aligned, &normals, &src_tree, face, target, params)?;
            let moved = t.apply(p);
            let hit = bvh.closest_point(moved, f64::INFINITY).ok_or_else(|| Error::mesh("target", "no triangles to snap landmarks to"))?;
            let (fitness, rmse) = regions.last().map_or((0.0, f64::INFINITY), |s| (s.icp.fitness, s.icp.rmse_abs));
            let rel = rmse / (0.01 * face);
            Ok(LandmarkMatch {
                name: l.name.clone(),
                vertex: l.vertex,
                target: TargetLandmark {
                    name: l.name.clone(),
                    position: hit.point.to_array(),
                    triangle: Some(hit.triangle),
                    barycentric: Some(hit.barycentric.to_array()),
                },
                residual_abs: hit.distance,
                region_rmse_abs: rmse,
                moved_abs: hit.point.distance(p),
                confidence: (fitness / (1.0 + rel * rel)).clamp(0.0, 1.0),
                regions,
                given: false,
                fitted: None,
            })
        })
        .collect()
}
