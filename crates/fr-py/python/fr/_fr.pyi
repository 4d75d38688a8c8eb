"""Type stubs of the native module fr._fr (wrapped and documented by fr/__init__.py)."""

from typing import Any, Optional

import numpy as np
import numpy.typing as npt

VERSION: str

class FrError(Exception):
    """A failed fr operation; ``kind`` and ``file`` as in the CLI's --json error."""
    kind: str
    file: str

class BadInputError(FrError):
    """Bad input (a file or argument fr refuses): exit code 2 on the command line."""

class Mesh:
    """A triangle mesh from numpy arrays: vertices float64 (N, 3), faces integer (M, 3) in 0..N,
    uv float64 (K, 2), uv_faces integer (M, 3) in 0..K, texture uint8 (H, W, 3|4); all
    C-contiguous and finite."""
    def __init__(
        self,
        vertices: npt.NDArray[np.float64],
        faces: npt.NDArray[np.integer],
        uv: Optional[npt.NDArray[np.float64]] = None,
        uv_faces: Optional[npt.NDArray[np.integer]] = None,
        texture: Optional[npt.NDArray[np.uint8]] = None,
    ) -> None: ...
    @staticmethod
    def load(path: str) -> "Mesh": ...
    @property
    def vertices(self) -> npt.NDArray[np.float64]: ...
    @property
    def faces(self) -> npt.NDArray[np.int64]: ...
    @property
    def uv(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def uv_faces(self) -> Optional[npt.NDArray[np.int64]]: ...
    @property
    def texture(self) -> Optional[npt.NDArray[np.uint8]]: ...

class Registration:
    @property
    def vertices(self) -> npt.NDArray[np.float64]: ...
    @property
    def mesh(self) -> Mesh: ...
    @property
    def landmarks_json(self) -> str: ...
    @property
    def report_json(self) -> str: ...
    @property
    def texture(self) -> Optional[npt.NDArray[np.uint8]]: ...
    def save(self, dir: str) -> None: ...

class Textured:
    @property
    def texture(self) -> Optional[npt.NDArray[np.uint8]]: ...
    @property
    def coverage(self) -> Optional[npt.NDArray[np.uint8]]: ...
    @property
    def report_json(self) -> str: ...
    @property
    def mesh(self) -> Mesh: ...
    def save(self, dir: str) -> None: ...

class Retargeted:
    @property
    def deltas(self) -> npt.NDArray[np.float64]: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def report_json(self) -> str: ...
    def save(self, path: str) -> None: ...

class Expressions:
    @property
    def neutral(self) -> npt.NDArray[np.float64]: ...
    @property
    def mesh(self) -> Mesh: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def deltas(self) -> npt.NDArray[np.float64]: ...
    @property
    def fits(self) -> npt.NDArray[np.float64]: ...
    @property
    def report_json(self) -> str: ...
    def save(self, dir: str) -> None: ...

def register(
    src: Any,
    tgt: Any,
    src_landmarks: Any,
    tgt_landmarks: Any = None,
    params: Optional[dict] = None,
    mode: str = "refined",
    texture: bool = False,
    texture_size: int = 2048,
    texture_padding: int = 16,
    allow_missing_texture: bool = False,
) -> Registration: ...
def texture(registered: Any, tgt: Any, size: int = 2048, padding: int = 16, params: Optional[dict] = None, allow_missing: bool = False) -> Textured: ...
def retarget(src: Any, registered: Any, anim: Any, scale: str = "jacobian") -> Retargeted: ...
def expressions(
    src: Any,
    src_landmarks: Any,
    neutral: Any,
    scans: list[tuple[str, Any]],
    registered: Any = None,
    params: Optional[dict] = None,
    texture: bool = False,
    texture_size: int = 2048,
    texture_padding: int = 16,
    allow_missing_texture: bool = False,
    src_basis: Optional[str] = None,
) -> Expressions: ...
def read_manifest(manifest: str) -> list[tuple[str, list[str]]]: ...
def run_batch_job(manifest: str, id: str, out: str) -> str: ...
def job_input_hash(manifest: str, id: str) -> str: ...
