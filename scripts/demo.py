"""Quickstart demo: blur a scikit-image picture with a preset lens (same as ``svblur-demo``).

    python scripts/demo.py --preset single_lens_camera --out out/
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from svblur.demo import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
