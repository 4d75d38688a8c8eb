"""fr — face registration from Python.

Fit a clean, animated source face mesh onto a scanned target face, as the ``fr`` command line
does, with numpy arrays in and out::

    import fr
    reg = fr.register("assets/ict_face/ict_face_neutral.obj",
                      "assets/lee_perry_smith/lee_perry_smith.obj",
                      "assets/ict_face/landmarks.json")
    print(reg.report["surface_error"])   # the registration's surface error (relative to the scan's diagonal)
    reg.save("out/lee")                  # exactly what `fr register --out out/lee` writes

    # A person's own blendshapes from a session of scans (``fr expressions``):
    ex = fr.expressions("assets/ict_face/ict_face_neutral.obj", "assets/ict_face/landmarks.json",
                        "session/neutral.obj", {"jaw_open": "session/jaw_open.obj"})
    ex.deltas[0]                         # float64 (N, 3): jaw_open as a displacement of ex.neutral

Meshes are file paths or :class:`Mesh` objects built from numpy arrays; landmarks are a path, the
JSON of a landmark file as a dict, or ``{name: vertex_id}`` (source) / ``{name: [x, y, z]}``
(target). Errors are :class:`BadInputError` (bad input: ``.kind``, ``.file`` and the one-line
message of the CLI's ``--json`` error) or :class:`FrError` (runtime failure). The work runs with
the GIL released. Batches: :mod:`fr.distributed` (Ray) and ``python -m fr.batch``.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _fr
from ._fr import BadInputError, FrError, Mesh

__all__ = [
    "register",
    "texture",
    "retarget",
    "expressions",
    "Mesh",
    "Registration",
    "Texture",
    "Retargeted",
    "Expressions",
    "Report",
    "BadInputError",
    "FrError",
]
__version__ = _fr.VERSION

PathLike = Union[str, "os.PathLike[str]"]
MeshLike = Union[PathLike, Mesh]


def _bad(what: str, message: str) -> BadInputError:
    """A BadInputError about argument ``what``, as the native side raises it."""
    e = BadInputError(f"{what}: {message}")
    e.kind, e.file = "invalid_input", what
    return e


def _path_or(x: Any) -> Any:
    """A path-like as str; anything else unchanged (the native side checks it)."""
    return os.fspath(x) if isinstance(x, os.PathLike) else x


class Report(dict):
    """``report.json`` as a dict (equal to ``json.load`` of the saved file).

    Keys of its ``registration`` section (the pipeline's report) can also be read at the top
    level: ``report["surface_error"]`` is ``report["registration"]["surface_error"]``.
    """

    def __missing__(self, key: str) -> Any:
        reg = dict.get(self, "registration")
        if isinstance(reg, dict) and key in reg:
            return reg[key]
        raise KeyError(key)


class Registration:
    """The result of :func:`register`.

    Attributes:
        vertices: the fitted source's vertices, float64 (N, 3) (the source's vertex order).
        faces: the source's triangles, int64 (M, 3).
        landmarks: ``{name: [x, y, z]}``, one target landmark per source landmark.
        report: the dict ``report.json`` holds (:class:`Report`).
        texture: the synthesized texture, uint8 (H, W, 4), or None without ``texture=True``.
        mesh: the fitted model as an :class:`Mesh` (faces, UVs, texture).
        quality: the dict ``quality.json`` holds: ``vertices.provenance`` ("fitted", "filled"
            or "rejected" per source vertex), ``vertices.confidence`` (in [0, 1]),
            ``summary`` (the headline, also ``report["summary"]``), ``regions``.
    """

    def __init__(self, native: Any):
        self._native = native
        self.report = Report(json.loads(native.report_json))
        self.quality = json.loads(native.quality_json)
        lms = json.loads(native.landmarks_json)["landmarks"]
        self.landmarks = {l["name"]: l["position"] for l in lms}

    @property
    def vertices(self) -> np.ndarray:
        return self._native.vertices

    @property
    def faces(self) -> np.ndarray:
        return self._native.mesh.faces

    @property
    def mesh(self) -> Mesh:
        return self._native.mesh

    @property
    def texture(self) -> Optional[np.ndarray]:
        return self._native.texture

    def save(self, dir: PathLike) -> None:
        """Writes exactly the folder ``fr register --out DIR`` writes (registered.obj,
        registered.glb, landmarks_target.json, quality.json, report.json; with the texture also
        registered.mtl, texture.png, texture_coverage.png). Each file is written atomically."""
        self._native.save(os.fspath(dir))


def register(
    src: MeshLike,
    tgt: MeshLike,
    src_landmarks: Union[PathLike, Mapping[str, Any]],
    *,
    tgt_landmarks: Union[None, PathLike, Mapping[str, Any]] = None,
    params: Optional[Mapping[str, Any]] = None,
    mode: str = "refined",
    texture: bool = False,
    texture_size: int = 2048,
    texture_padding: int = 16,
    allow_missing_texture: bool = False,
    confidence_colors: bool = False,
) -> Registration:
    """Fits the source face ``src`` onto the scan ``tgt`` (``fr register``).

    Args:
        src: the clean source face: a mesh file (.obj, .glb/.gltf, .ply) or an :class:`Mesh`.
        tgt: the target scan, in any unit, position and orientation (file or :class:`Mesh`).
        src_landmarks: source landmarks: a file, its JSON as a dict, or ``{name: vertex_id}``.
        tgt_landmarks: known target landmark positions (file, dict, or ``{name: [x, y, z]}``);
            without them the alignment and every landmark are found automatically.
        params: pipeline parameters, the JSON of ``--config`` as a dict (any subset of
            fr-core's ``RegisterParams``; unknown fields are refused). ``mode`` wins over its
            ``"mode"``.
        mode: ``"refined"`` (default) or ``"seed"`` (landmarks + TPS only).
        texture: also transfer the scan's texture into the source's UV layout.
        texture_size, texture_padding, allow_missing_texture: as ``--texture-size``,
            ``--texture-padding``, ``--allow-missing-texture``.
        confidence_colors: as ``--confidence-colors``: the saved ``registered.glb`` also gets
            ``COLOR_0``, the confidence's colour.

    Returns:
        A :class:`Registration`; with file inputs its outputs are bit-identical to the CLI's.
        Nothing is written until :meth:`Registration.save` (its report's ``write_seconds``
        is 0).

    Raises:
        BadInputError: a bad file or argument (the message names it).
        FrError: a runtime failure.
    """
    native = _fr.register(
        _path_or(src),
        _path_or(tgt),
        _path_or(src_landmarks),
        _path_or(tgt_landmarks),
        dict(params) if params is not None else None,
        mode,
        texture,
        texture_size,
        texture_padding,
        allow_missing_texture,
        confidence_colors,
    )
    return Registration(native)


class Texture:
    """The result of :func:`texture`: ``.texture`` and ``.coverage`` (uint8 (H, W, 4), None when
    skipped), ``.report`` (the report's ``texture`` section), ``.mesh``, ``.save(dir)``."""

    def __init__(self, native: Any):
        self._native = native
        self.report = json.loads(native.report_json)

    @property
    def texture(self) -> Optional[np.ndarray]:
        return self._native.texture

    @property
    def coverage(self) -> Optional[np.ndarray]:
        return self._native.coverage

    @property
    def mesh(self) -> Mesh:
        return self._native.mesh

    def save(self, dir: PathLike) -> None:
        """Writes texture.png, texture_coverage.png, registered.obj (+ .mtl), registered.glb and
        report.json into ``dir``, as ``fr texture --out DIR`` does."""
        self._native.save(os.fspath(dir))


def texture(
    registered: Union[MeshLike, Registration],
    tgt: MeshLike,
    *,
    size: int = 2048,
    padding: int = 16,
    params: Optional[Mapping[str, Any]] = None,
    allow_missing: bool = False,
) -> Texture:
    """Transfers the scan's texture onto a fitted model (``fr texture``).

    Args:
        registered: the fitted model: a :class:`Registration`, an :class:`Mesh` with the source's
            UVs, a mesh file, or a folder written by ``fr register``.
        tgt: the scan with texture coordinates and a texture (a file with its image, or an
            :class:`Mesh` with ``texture``).
        size, padding: texture size and island padding, pixels.
        params: any subset of fr-core's ``TextureParams`` as a dict.
        allow_missing: a missing or unreadable scan texture skips the step instead of failing.
    """
    if isinstance(registered, Registration):
        registered = registered.mesh
    native = _fr.texture(_path_or(registered), _path_or(tgt), size, padding, dict(params) if params is not None else None, allow_missing)
    return Texture(native)


class Retargeted:
    """The result of :func:`retarget`: ``.deltas`` (float64 (T, N, 3), per-vertex displacements on
    the registered model), ``.names``, ``.report`` and ``.save(path)`` (a GLB, as ``fr retarget``)."""

    def __init__(self, native: Any):
        self._native = native
        self.report = json.loads(native.report_json)
        self.names = list(native.names)

    @property
    def deltas(self) -> np.ndarray:
        return self._native.deltas

    def save(self, path: PathLike) -> None:
        """Writes the registered model with one morph target per field (and the animation) as GLB."""
        self._native.save(os.fspath(path))


def retarget(
    src: MeshLike,
    registered: Union[MeshLike, Registration],
    anim: Union[PathLike, np.ndarray],
    *,
    scale: str = "auto",
    registration_report: Optional[PathLike] = None,
) -> Retargeted:
    """Replays the source's animation on the registered model (``fr retarget``).

    Args:
        src: the source (rest) mesh the animation is defined on.
        registered: the fitted model (a :class:`Registration`, an :class:`Mesh` or a file).
        anim: a GLB with morph targets on the source's vertices, or float64 displacements (T, N, 3).
        scale: ``"auto"`` (``"prior"`` when the registration's report has a prior fit, else
            ``"jacobian"``), ``"prior"`` (displacements mapped by the rotation and scale of the
            registration's prior fit), ``"jacobian"`` (by the registration's Jacobian) or ``"none"``.
        registration_report: ``fr register``'s report.json, for the prior fit; default: the
            :class:`Registration`'s own report, or report.json beside a registered file.
    """
    report_json = None
    if isinstance(registered, Registration):
        report_json = registered._native.report_json
        registered = registered.mesh
    report_path = os.fspath(registration_report) if registration_report is not None else None
    return Retargeted(_fr.retarget(_path_or(src), _path_or(registered), _path_or(anim), scale, report_json if report_path is None else None, report_path))


class Expressions:
    """The result of :func:`expressions`: a person's own blendshapes on the fitted neutral.

    Attributes:
        neutral: the fitted neutral's vertices, float64 (N, 3) (the source's vertex order).
        faces: the source's triangles, int64 (M, 3).
        names: the tracked scans' names (the morph targets), in the order given; a scan that was
            rejected or failed is not among them (the report says why).
        deltas: float64 (K, N, 3): expression ``names[k]`` as a displacement of ``neutral``, in
            the neutral scan's frame with the head motion removed (blendshapes.glb's morph targets).
        fits: float64 (K, N, 3): each tracked scan's fit in its own scan's frame
            (``NAME/registered.obj``).
        report: the dict ``report.json`` holds.
        mesh: the fitted neutral as an :class:`Mesh` (faces, UVs).
    """

    def __init__(self, native: Any):
        self._native = native
        self.report = json.loads(native.report_json)
        self.names = list(native.names)

    @property
    def neutral(self) -> np.ndarray:
        return self._native.neutral

    @property
    def faces(self) -> np.ndarray:
        return self._native.mesh.faces

    @property
    def mesh(self) -> Mesh:
        return self._native.mesh

    @property
    def deltas(self) -> np.ndarray:
        return self._native.deltas

    @property
    def fits(self) -> np.ndarray:
        return self._native.fits

    def blendshapes(self) -> "dict[str, np.ndarray]":
        """``{name: float64 (N, 3) displacement}``, one per tracked scan."""
        return dict(zip(self.names, self._native.deltas))

    def save(self, dir: PathLike) -> None:
        """Writes exactly the folder ``fr expressions --out DIR`` writes (registered.obj,
        blendshapes.glb, NAME/registered.obj, report.json, and what ``fr register`` writes for a
        neutral registered here; with ``texture=True`` the neutral's texture). Each file is
        written atomically."""
        self._native.save(os.fspath(dir))


ScanLike = Union[Mapping[str, MeshLike], Sequence[Tuple[str, MeshLike]]]


def expressions(
    src: MeshLike,
    src_landmarks: Union[PathLike, Mapping[str, Any]],
    neutral: MeshLike,
    scans: ScanLike,
    *,
    registered: Union[None, PathLike, Registration] = None,
    params: Optional[Mapping[str, Any]] = None,
    texture: bool = False,
    texture_size: int = 2048,
    texture_padding: int = 16,
    allow_missing_texture: bool = False,
    src_basis: Optional[PathLike] = None,
) -> Expressions:
    """A person's own blendshapes from an expression session (``fr expressions``).

    The neutral scan is registered as ``fr register`` does (or ``registered`` is reused), then
    every expression scan is tracked from the neutral fit: the rigid head motion and the
    expression, first as a combination of the expression prior's blendshapes carried onto the
    fitted neutral, then each blendshape used reshaped by a smooth gain field.

    Args:
        src: the clean source face: a mesh file or an :class:`Mesh`.
        src_landmarks: source landmarks: a file, its JSON as a dict, or ``{name: vertex_id}``.
        neutral: the session's neutral scan (file or :class:`Mesh`).
        scans: the expression scans of the same person: ``{name: scan}`` or a sequence of
            ``(name, scan)`` pairs (names: 1-64 letters, digits, ``_`` or ``-``, unique; each
            scan a file or an :class:`Mesh`).
        registered: reuse a fit of the neutral instead of registering it: a folder written by
            ``fr register`` (``--registered``) or a :class:`Registration`.
        params: tracking parameters, the JSON of ``--config`` as a dict (any subset of fr-core's
            ``TrackParams``; unknown fields are refused).
        texture, texture_size, texture_padding, allow_missing_texture: the neutral's texture,
            as ``--texture``, ``--texture-size``, ``--texture-padding``, ``--allow-missing-texture``.
        src_basis: the expression prior's blendshapes (a GLB whose morph targets are on the
            source's vertices), as ``--src-basis``; default: the built-in face prior's.

    Returns:
        An :class:`Expressions`; with file inputs ``save(dir)`` writes files bit-identical to
        the CLI's. Nothing is written until :meth:`Expressions.save`. A scan that is rejected
        (not the same person) or fails is left out and named in a ``RuntimeWarning`` and in
        ``report["warnings"]``.

    Raises:
        BadInputError: a bad file or argument (the message names it: ``scans``, ``src``, …).
        FrError: a runtime failure, or no scan tracked at all.
    """
    if isinstance(scans, Mapping):
        pairs = list(scans.items())
    elif isinstance(scans, (str, bytes, os.PathLike)) or not isinstance(scans, Sequence):
        raise _bad("scans", "expected {name: scan} or a sequence of (name, scan) pairs")
    else:
        pairs = list(scans)
    norm = []
    for p in pairs:
        if not (isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str)):
            raise _bad("scans", f"expected (name, scan) pairs with str names, got {p!r:.80}")
        norm.append((p[0], _path_or(p[1])))
    if isinstance(registered, Registration):
        registered = registered._native
    native = _fr.expressions(
        _path_or(src),
        _path_or(src_landmarks),
        _path_or(neutral),
        norm,
        _path_or(registered),
        dict(params) if params is not None else None,
        texture,
        texture_size,
        texture_padding,
        allow_missing_texture,
        os.fspath(src_basis) if src_basis is not None else None,
    )
    out = Expressions(native)
    for w in out.report.get("warnings", []):
        warnings.warn(w, RuntimeWarning, stacklevel=2)
    return out
