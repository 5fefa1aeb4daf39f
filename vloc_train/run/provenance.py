"""Where a result came from: the git commit of the code and a hash of the resolved config."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

# Config sections that describe where a run is, not what it computes: excluded from the hash.
_NOT_HASHED = ("paths", "hydra", "ckpt_path", "experiment_name", "tags")


def git_sha(directory: str | Path | None = None) -> str:
    """HEAD's commit (with ``-dirty`` if tracked files changed), or "unknown" outside a git checkout."""
    where = Path(directory) if directory is not None else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}-dirty" if dirty else sha


def config_hash(config: dict[str, Any]) -> str:
    """12 hex digits of sha256 over the config's canonical JSON (location keys left out)."""
    kept = {key: value for key, value in config.items() if key not in _NOT_HASHED}
    text = json.dumps(kept, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]
