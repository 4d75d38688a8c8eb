//! The built-in face prior and the cache of its transfers onto source faces
//! ([`crate::prior`] is the algorithm).
//!
//! The prior ships inside the library (`assets/prior/ict_face_prior.bin`, written by
//! `scripts/make_face_prior.py` from the ICT-FaceKit model, MIT): the neutral template, its 68
//! iBUG landmarks and 93 modes (40 identity modes, 53 expression blendshapes). A transfer onto
//! a source of another topology takes a registration (about a second), so its result is cached,
//! keyed by the source's content (positions, triangles, landmarks), the prior, the transfer
//! parameters and fr's version: a file `prior-<key>.bin` in the cache folder, written
//! atomically. A cache file that cannot be read as the right transfer is ignored and rewritten.

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::{display, write_atomic};
use crate::basis::ShapeBasis;
use crate::landmarks::SourceLandmark;
use crate::prior::{FacePrior, PriorOrigin, TransferParams, TransferReport};
use crate::{Error, Mesh, Result};

static BUILTIN: &[u8] = include_bytes!("../../../../assets/prior/ict_face_prior.bin");

/// Name of the built-in prior in reports.
pub const BUILTIN_NAME: &str = "ICT-FaceKit (40 identity modes + 53 expression blendshapes)";

/// The built-in face prior.
pub fn builtin_prior() -> Result<FacePrior> {
    parse_prior(BUILTIN, BUILTIN_NAME)
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    what: &'a str,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else { return Err(Error::input(self.what, format!("truncated at byte {}", self.at))) };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_bits(self.u32()?))
    }
    fn name(&mut self) -> Result<String> {
        let n = self.u16()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| Error::input(self.what, "a name is not UTF-8"))
    }
    fn count(&mut self, max: usize, item_bytes: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        if n > max || n.saturating_mul(item_bytes) > self.bytes.len() {
            return Err(Error::input(self.what, format!("count {n} does not fit the file")));
        }
        Ok(n)
    }
}

fn parse_prior(bytes: &[u8], name: &str) -> Result<FacePrior> {
    let mut r = Reader { bytes, at: 0, what: name };
    if r.take(8)? != b"FRPRIOR1" {
        return Err(Error::input(name, "not an fr face prior (bad magic)"));
    }
    let n = r.count(10_000_000, 12)?;
    let m = r.count(20_000_000, 12)?;
    let l = r.count(10_000, 6)?;
    let k = r.count(10_000, 6)?;
    let positions = (0..n).map(|_| Ok(DVec3::new(r.f32()? as f64, r.f32()? as f64, r.f32()? as f64))).collect::<Result<Vec<_>>>()?;
    let triangles = (0..m).map(|_| Ok([r.u32()?, r.u32()?, r.u32()?])).collect::<Result<Vec<_>>>()?;
    let landmarks = (0..l)
        .map(|_| Ok((r.u32()?, r.name()?)))
        .map(|x: Result<(u32, String)>| x.map(|(vertex, name)| SourceLandmark { name, vertex }))
        .collect::<Result<Vec<_>>>()?;
    let mut basis = ShapeBasis::default();
    for _ in 0..k {
        basis.names.push(r.name()?);
        let scale = r.f32()? as f64;
        let q = r.take(6 * n)?;
        let v = |i: usize| i16::from_le_bytes([q[2 * i], q[2 * i + 1]]) as f64 * scale;
        basis.deltas.push((0..n).map(|i| DVec3::new(v(3 * i), v(3 * i + 1), v(3 * i + 2))).collect());
    }
    let template = Mesh::new(positions, triangles);
    template.validate(name)?;
    crate::landmarks::validate_source(&landmarks, &template, name)?;
    basis.validate(n, name)?;
    Ok(FacePrior { name: name.to_string(), template, landmarks, basis })
}

#[derive(Serialize, Deserialize)]
struct CacheHeader {
    key: String,
    vertices: usize,
    names: Vec<String>,
    transfer: serde_json::Value,
}

/// The default cache folder: $FR_CACHE_DIR, else $XDG_CACHE_HOME/fr, else $HOME/.cache/fr.
pub fn default_cache_dir() -> Option<PathBuf> {
    let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    env("FR_CACHE_DIR").or_else(|| env("XDG_CACHE_HOME").map(|d| d.join("fr"))).or_else(|| env("HOME").map(|d| d.join(".cache/fr")))
}

/// The cache key of a transfer (hex FNV-1a 64 of what decides it).
pub fn transfer_key(prior: &FacePrior, source: &Mesh, landmarks: &[SourceLandmark], params: &TransferParams) -> String {
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    h.eat(crate::VERSION.as_bytes());
    h.eat(prior.name.as_bytes());
    h.eat(&(prior.template.positions.len() as u64).to_le_bytes());
    for p in &source.positions {
        for c in p.to_array() {
            h.eat(&c.to_bits().to_le_bytes());
        }
    }
    for t in &source.triangles {
        for v in t {
            h.eat(&v.to_le_bytes());
        }
    }
    for l in landmarks {
        h.eat(l.name.as_bytes());
        h.eat(&l.vertex.to_le_bytes());
    }
    h.eat(serde_json::to_string(params).unwrap_or_default().as_bytes());
    format!("{:016x}", h.0)
}

struct Fnv(u64);

impl Fnv {
    fn eat(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

/// The prior's modes on `source`: taken as they are when the source is the template, else read
/// from `cache_dir` when a transfer for this content is there, else transferred (and written
/// there when `cache_dir` is given).
pub fn source_prior(
    prior: &FacePrior,
    source: &Mesh,
    landmarks: &[SourceLandmark],
    params: &TransferParams,
    cache_dir: Option<&Path>,
) -> Result<(ShapeBasis, PriorOrigin)> {
    let origin = |transfer, cached, cache_file: Option<&PathBuf>, cache_note| PriorOrigin {
        prior: prior.name.clone(),
        modes: prior.basis.len(),
        transfer,
        cached,
        cache_file: cache_file.map(|p| display(p)),
        cache_note,
    };
    if prior.is_template(source) {
        let (basis, report) = prior.transfer(source, landmarks, params)?;
        return Ok((basis, origin(report, false, None, Some("the source is the prior's template: no transfer".into()))));
    }
    let key = transfer_key(prior, source, landmarks, params);
    let file = cache_dir.map(|d| d.join(format!("prior-{key}.bin")));
    if let Some(f) = &file
        && let Some((basis, report)) = read_cache(f, &key, source.positions.len())
    {
        let transfer = serde_json::from_value(report).ok();
        if let Some(transfer) = transfer {
            return Ok((basis, origin(transfer, true, file.as_ref(), None)));
        }
    }
    let (basis, report) = prior.transfer(source, landmarks, params)?;
    let note = match (&file, cache_dir) {
        (Some(f), Some(d)) => {
            std::fs::create_dir_all(d).map_err(|e| e.to_string()).and_then(|_| write_cache(f, &key, &basis, &report).map_err(|e| e.to_string())).err()
        }
        _ => Some("no cache folder".into()),
    };
    let written = note.is_none().then_some(file.as_ref()).flatten();
    Ok((basis, origin(report, false, written, note.map(|e| format!("not cached: {e}")))))
}

fn write_cache(path: &Path, key: &str, basis: &ShapeBasis, report: &TransferReport) -> Result<()> {
    let header = CacheHeader {
        key: key.to_string(),
        vertices: basis.deltas.first().map_or(0, Vec::len),
        names: basis.names.clone(),
        transfer: serde_json::to_value(report).map_err(|e| Error::input(display(path), e.to_string()))?,
    };
    let json = serde_json::to_vec(&header).map_err(|e| Error::input(display(path), e.to_string()))?;
    let mut out = b"FRPRCACHE1".to_vec();
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for mode in &basis.deltas {
        for v in mode {
            for c in v.as_vec3().to_array() {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    write_atomic(path, &out)
}

fn read_cache(path: &Path, key: &str, vertices: usize) -> Option<(ShapeBasis, serde_json::Value)> {
    let bytes = std::fs::read(path).ok()?;
    let rest = bytes.strip_prefix(b"FRPRCACHE1")?;
    let len = u64::from_le_bytes(rest.get(..8)?.try_into().ok()?) as usize;
    let header: CacheHeader = serde_json::from_slice(rest.get(8..8usize.checked_add(len)?)?).ok()?;
    let data = &rest[8 + len..];
    if header.key != key || header.vertices != vertices || data.len() != header.names.len() * vertices * 12 {
        return None;
    }
    let f = |i: usize| f32::from_le_bytes([data[4 * i], data[4 * i + 1], data[4 * i + 2], data[4 * i + 3]]) as f64;
    let deltas =
        (0..header.names.len()).map(|k| (0..vertices).map(|v| (k * vertices + v) * 3).map(|o| DVec3::new(f(o), f(o + 1), f(o + 2))).collect()).collect();
    let basis = ShapeBasis { names: header.names, deltas };
    basis.validate(vertices, &display(path)).ok()?;
    Some((basis, header.transfer))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_prior_is_the_bundled_ict_face_with_its_modes() {
        let p = builtin_prior().unwrap();
        let ict = crate::io::read_mesh_default(concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets/ict_face/ict_face_neutral.obj")).unwrap();
        assert!(p.is_template(&ict), "the prior's template must be the bundled ICT neutral (same triangles)");
        let worst = p.template.positions.iter().zip(&ict.positions).map(|(a, b)| a.distance(*b)).fold(0.0, f64::max);
        assert!(worst < 1e-5, "template positions off the OBJ by {worst} cm (f32 storage: ~1e-6)");
        assert_eq!(p.basis.len(), 93);
        assert_eq!(p.landmarks.len(), 68);
        // The identity modes agree with the bundled GLB of them to the 16-bit quantisation.
        let glb = crate::io::read_shape_basis(
            concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets/ict_face/ict_face_identity.glb"),
            ict.positions.len(),
            &Default::default(),
        )
        .unwrap();
        for (a, b) in p.basis.deltas.iter().zip(&glb.deltas).take(40) {
            let max = b.iter().map(|v| v.abs().max_element()).fold(0.0, f64::max);
            let err = a.iter().zip(b).map(|(x, y)| (*x - *y).abs().max_element()).fold(0.0, f64::max);
            assert!(err <= max / 32767.0 * 0.5 + 1e-7, "quantisation error {err} for a mode of max {max}");
        }
    }

    #[test]
    fn the_builtin_expression_modes_are_the_bundled_ict_blendshapes() {
        let p = builtin_prior().unwrap();
        let expr = crate::prior::expression_modes(&p.basis);
        let n = p.template.positions.len();
        let glb = crate::io::read_shape_basis(concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets/ict_face/ict_face_expressions.glb"), n, &Default::default())
            .unwrap();
        assert_eq!(expr.names, glb.names, "the 53 ICT blendshapes, by name and in order");
        assert_eq!(expr.len() + 40, p.basis.len());
        for ((a, b), name) in expr.deltas.iter().zip(&glb.deltas).zip(&expr.names) {
            let max = b.iter().map(|v| v.abs().max_element()).fold(0.0, f64::max);
            let err = a.iter().zip(b).map(|(x, y)| (*x - *y).abs().max_element()).fold(0.0, f64::max);
            assert!(err <= max / 32767.0 * 0.5 + 1e-7, "{name}: quantisation error {err} for a mode of max {max}");
        }
    }

    #[test]
    fn truncated_or_foreign_bytes_are_errors() {
        for n in [0, 7, 8, 20, 1000] {
            assert!(parse_prior(&BUILTIN[..n], "p").is_err(), "{n} bytes");
        }
        let mut bad = BUILTIN.to_vec();
        bad[0] = b'X';
        assert!(parse_prior(&bad, "p").unwrap_err().to_string().contains("magic"));
    }

    /// The template with its vertices in reverse order: another topology as far as the prior can
    /// tell, the same surface.
    fn reversed(p: &FacePrior) -> (Mesh, Vec<SourceLandmark>) {
        let n = p.template.positions.len() as u32;
        let positions = p.template.positions.iter().rev().copied().collect();
        let triangles = p.template.triangles.iter().map(|t| t.map(|v| n - 1 - v)).collect();
        let lms = p.landmarks.iter().map(|l| SourceLandmark { name: l.name.clone(), vertex: n - 1 - l.vertex }).collect();
        (Mesh::new(positions, triangles), lms)
    }

    #[test]
    fn a_transfer_onto_a_renumbered_template_gives_back_its_own_modes_and_is_cached_exactly() {
        let p = builtin_prior().unwrap();
        let (src, lms) = reversed(&p);
        assert!(!p.is_template(&src));
        let dir = std::env::temp_dir().join(format!("fr-prior-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (basis, first) = source_prior(&p, &src, &lms, &TransferParams::default(), Some(&dir)).unwrap();
        assert!(!first.cached && first.cache_file.is_some(), "{first:?}");
        let n = src.positions.len();
        // Mode by mode, the transferred deltas match the template's at the same surface points:
        // the template's fit onto itself is exact up to the refinement's tolerance, so the
        // error is a small share of each mode's size.
        for (k, mode) in basis.deltas.iter().enumerate() {
            let truth: Vec<DVec3> = (0..n).map(|v| p.basis.deltas[k][n - 1 - v]).collect();
            let size = truth.iter().map(|d| d.length()).sum::<f64>();
            let err = mode.iter().zip(&truth).map(|(a, b)| a.distance(*b)).sum::<f64>();
            assert!(err <= 0.05 * size, "mode {}: transfer error {:.3} of its size", p.basis.names[k], err / size);
        }
        let (again, second) = source_prior(&p, &src, &lms, &TransferParams::default(), Some(&dir)).unwrap();
        assert!(second.cached, "{second:?}");
        assert_eq!(again, basis, "the cached transfer is the computed one bit for bit");
        // A damaged cache file is ignored and rewritten.
        let file = PathBuf::from(second.cache_file.unwrap());
        std::fs::write(&file, b"FRPRCACHE1garbage").unwrap();
        let (third, origin) = source_prior(&p, &src, &lms, &TransferParams::default(), Some(&dir)).unwrap();
        assert!(!origin.cached);
        assert_eq!(third, basis);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
