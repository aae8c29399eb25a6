"""Regenerate problems/puma560/{calibration,validation}.csv from the thesis text (appendix C).

Appendix C prints two 4×4 poses side by side per block: the left one is pose
2k−1 and the right one pose 2k. With that order the nominal PUMA model misses
the measurements by 13–35 mm; any other pairing misses by hundreds of mm
(``tests/test_data.py`` checks this).

Usage::

    python scripts/extract_thesis_data.py [--thesis PATH] [--out problems/puma560]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_THESIS = ROOT.parent / "shared" / "thesis" / "ives1995_robot_calibration_without_scaling.txt"


def _numbers(line: str) -> list[float]:
    try:
        return [float(x) for x in line.split()]
    except ValueError:
        return []


def parse_appendix_c(text: str) -> dict[str, pd.DataFrame]:
    lines = text.splitlines()
    start = next(i for i, l in enumerate(lines) if l.strip() == "MEASUREMENTS USED FOR PUMA ROBOT")
    sections: dict[str, dict[str, list]] = {}
    current = None
    part = None
    for line in lines[start:]:
        s = line.strip()
        if s == "Measurements Used for Calibration":
            current, part = "calibration", None
        elif s == "Measurements Used for Performance Comparison":
            current, part = "validation", None
        elif s == "Joint Angles":
            part = "q"
        elif s == "Pose Measurements":
            part = "pose"
        elif s == "VITA":
            break
        elif current and part:
            nums = _numbers(line)
            if nums:
                sections.setdefault(current, {"q": [], "pose": []})[part].append(nums)
    out = {}
    for name, sec in sections.items():
        q = sec["q"]
        rows = sec["pose"]
        if len(rows) % 4:
            raise ValueError(f"{name}: pose rows not a multiple of 4")
        poses = []
        for b in range(0, len(rows), 4):
            block = rows[b : b + 4]
            for half in (0, 1):  # left = pose 2k-1, right = pose 2k
                if all(len(r) >= 4 * (half + 1) for r in block):
                    poses.append([r[4 * half : 4 * half + 4] for r in block])
        if len(poses) != len(q):
            raise ValueError(f"{name}: {len(q)} joint rows but {len(poses)} poses")
        recs = []
        for k, (qq, T) in enumerate(zip(q, poses), start=1):
            rec = {"pose": k}
            rec.update({f"q{j + 1}": v for j, v in enumerate(qq)})
            rec.update({"x": T[0][3], "y": T[1][3], "z": T[2][3]})
            rec.update({f"r{i + 1}{j + 1}": T[i][j] for i in range(3) for j in range(3)})
            recs.append(rec)
        out[name] = pd.DataFrame(recs)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--thesis", default=str(DEFAULT_THESIS))
    ap.add_argument("--out", default=str(ROOT / "problems" / "puma560"))
    a = ap.parse_args(argv)
    data = parse_appendix_c(Path(a.thesis).read_text())
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, df in data.items():
        df.to_csv(out / f"{name}.csv", index=False, float_format="%.6f")
        print(f"{out / (name + '.csv')}: {len(df)} poses")


if __name__ == "__main__":
    main()
