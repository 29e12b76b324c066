#!/usr/bin/env python
"""Blur a file or folder of images with a lens: a thin wrapper of ``svblur-simulate``.

Usage: ``python scripts/simulate.py INPUT OUTPUT (--preset NAME | --lens FILE | --blur K=V ... |
--random) [--seed S] [--workers N] [--rank R --world-size W]``; ``--help`` lists every option.
"""
from svblur.simulate import main

if __name__ == "__main__":
    raise SystemExit(main())
