#!/usr/bin/env python3
"""Derive the bundled star catalogue ``startracker_align/core/data/bsc5_compact.csv``.

Developer tool, run by hand (not part of the installed package, never run at run time)::

    python3 tools/make_catalog.py /path/to/bsc5.dat \
        [--output startracker_align/core/data/bsc5_compact.csv]

Input: the Yale Bright Star Catalogue, 5th Revised Edition (Hoffleit & Warren 1991, CDS/ADC
V/50), fixed-width text with 1-based byte columns (V/50 ReadMe):

=========  ===========================================
bytes      field
=========  ===========================================
1-4        HR number
76-77      RA J2000, hours
78-79      RA J2000, minutes
80-83      RA J2000, seconds (F4.1)
84         Dec J2000 sign
85-86      Dec J2000, degrees
87-88      Dec J2000, arcminutes
89-90      Dec J2000, arcseconds
103-107    visual magnitude V (F5.2)
149-154    proper motion RA, arcsec/yr (F6.3)
155-160    proper motion Dec, arcsec/yr (F6.3)
=========  ===========================================

Lines whose RA field is blank (non-stellar entries without a position) are skipped. The output
keeps positions in degrees with 7 decimals (1e-7 deg = 0.00036 arcsec, far below the 0.1 s of RA
= 1.5 arcsec and 1 arcsec of Dec resolution of the source, so the derivation loses nothing at the
0.01 arcsec level), V with 2 decimals and proper motions with 3 decimals, exactly as in the source.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_OUTPUT = (Path(__file__).resolve().parent.parent
                  / "startracker_align" / "core" / "data" / "bsc5_compact.csv")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from startracker_align.core.catalog import CATALOG_COLUMNS as COLUMNS  # noqa: E402  (one source)


def _field(line: str, first: int, last: int) -> str:
    """Bytes ``first..last`` (1-based, inclusive) of ``line``, stripped."""
    return line[first - 1:last].strip()


def _number(line: str, first: int, last: int, what: str, lineno: int) -> float:
    text = _field(line, first, last)
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"line {lineno}: expected a number for {what} in bytes {first}-{last}, got {text!r}"
        ) from None


def parse_bsc5(lines: list[str]) -> list[tuple[int, float, float, float, float, float]]:
    """Rows ``(hr, ra_deg, dec_deg, vmag, pm_ra_arcsec_per_yr, pm_dec_arcsec_per_yr)``.

    Raises ``ValueError`` naming the line for a malformed positioned entry.
    """
    rows = []
    for lineno, raw in enumerate(lines, start=1):
        line = raw.rstrip("\n")
        if not line.strip():
            continue
        if not _field(line, 76, 83):
            continue  # no position (non-stellar entry)
        hr = int(_number(line, 1, 4, "HR", lineno))
        ra_h = _number(line, 76, 77, "RA hours", lineno)
        ra_m = _number(line, 78, 79, "RA minutes", lineno)
        ra_s = _number(line, 80, 83, "RA seconds", lineno)
        sign_text = _field(line, 84, 84)
        if sign_text not in ("+", "-"):
            raise ValueError(
                f"line {lineno}: expected Dec sign '+' or '-' in byte 84, got {sign_text!r}")
        dec_d = _number(line, 85, 86, "Dec degrees", lineno)
        dec_m = _number(line, 87, 88, "Dec arcminutes", lineno)
        dec_s = _number(line, 89, 90, "Dec arcseconds", lineno)
        vmag = _number(line, 103, 107, "V magnitude", lineno)
        pm_ra = float(_field(line, 149, 154) or 0.0)
        pm_dec = float(_field(line, 155, 160) or 0.0)
        ra_deg = 15.0 * (ra_h + ra_m / 60.0 + ra_s / 3600.0)
        dec_deg = (dec_d + dec_m / 60.0 + dec_s / 3600.0) * (-1.0 if sign_text == "-" else 1.0)
        if not (0.0 <= ra_deg < 360.0 and -90.0 <= dec_deg <= 90.0):
            raise ValueError(
                f"line {lineno}: position out of range: RA {ra_deg} deg, Dec {dec_deg} deg")
        rows.append((hr, ra_deg, dec_deg, vmag, pm_ra, pm_dec))
    return rows


HEADER = """\
# Bundled star catalogue of startracker_align (package data; do not edit by hand).
# Source: Yale Bright Star Catalogue, 5th Revised Edition, Hoffleit & Warren (1991),
#         CDS/ADC catalogue V/50 (file bsc5.dat); public-domain star data.
# Derivation: tools/make_catalog.py; entries without a position skipped ({n} stars kept);
#         RA = 15 (h + m/60 + s/3600), Dec = sign (d + m/60 + s/3600); no other change.
# Frame / epoch: J2000 equatorial (FK5, taken as ICRF), positions at epoch J2000.0.
# Columns:
#   hr                    HR number (catalogue id), integer
#   ra_deg                right ascension J2000, degrees, [0, 360)
#   dec_deg               declination J2000, degrees, [-90, 90]
#   vmag                  visual magnitude V, mag
#   pm_ra_arcsec_per_yr   annual proper motion in RA as given by V/50, arcsec/yr
#   pm_dec_arcsec_per_yr  annual proper motion in Dec, arcsec/yr
"""


def write_csv(rows, output: Path) -> None:
    output.parent.mkdir(parents=True, exist_ok=True)
    with open(output, "w", encoding="ascii", newline="\n") as f:
        f.write(HEADER.format(n=len(rows)))
        f.write(",".join(COLUMNS) + "\n")
        for hr, ra, dec, v, pmra, pmdec in rows:
            f.write(f"{hr},{ra:.7f},{dec:.7f},{v:.2f},{pmra:.3f},{pmdec:.3f}\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bsc5", type=Path, help="path to bsc5.dat (CDS V/50)")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="CSV to write")
    args = parser.parse_args(argv)
    with open(args.bsc5, encoding="ascii", errors="strict") as f:
        rows = parse_bsc5(f.readlines())
    write_csv(rows, args.output)
    print(f"wrote {len(rows)} stars to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
