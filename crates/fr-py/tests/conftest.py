"""Shared paths for the fr Python tests: the bundled assets and the `fr` binary (FR_BIN, set by
scripts/test.sh; else the workspace's target/{debug,release}/fr)."""

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
ASSETS = ROOT / "assets"
SRC = ASSETS / "ict_face" / "ict_face_neutral.obj"
SRC_LM = ASSETS / "ict_face" / "landmarks.json"
TGT = ASSETS / "lee_perry_smith" / "lee_perry_smith.obj"


def fr_bin() -> str:
    env = os.environ.get("FR_BIN")
    if env:
        return env
    for p in (ROOT / "target" / "debug" / "fr", ROOT / "target" / "release" / "fr"):
        if p.is_file():
            return str(p)
    raise RuntimeError("the fr binary is needed (build it with cargo, or set FR_BIN)")


def run_fr(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([fr_bin(), *args], capture_output=True, text=True, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"fr {args}: {r.stderr}")
    return r


def stable(v):
    """A report without what varies between runs: wall times, the thread count."""
    if isinstance(v, dict):
        return {k: stable(x) for k, x in v.items() if not (k.endswith("seconds") or k in ("timings", "threads"))}
    if isinstance(v, list):
        return [stable(x) for x in v]
    return v
