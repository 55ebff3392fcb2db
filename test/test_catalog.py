"""Tests of the bundled star catalogue (core/catalog.py) and its derivation tool."""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from startracker_align.core.catalog import CATALOG_COLUMNS, load_catalog, radec_to_unit

ARCSEC_RAD = np.pi / (180.0 * 3600.0)

# Verbatim lines of bsc5.dat (CDS V/50), copied so the tests never read the shared data.
BSC5_HR1 = (
    "   1          BD+44 4550      3 36042          46           000001.1+444022000509.9+451345"
    "114.44-16.88 6.70  +0.07 +0.08         A1Vn               -0.012-0.018      -018      195 "
    " 4.2  21.6AC   3"
)
BSC5_HR2491 = (
    "2491  9Alp CMaBD-16 1591  48915151881 257I   5423           064044.6-163444064508.9-164258"
    "227.22-08.88-1.46   0.00 -0.05 -0.03   A1Vm               -0.553-1.205 +.375-008SBO    13 "
    "10.3  11.2AB   4*"
)
BSC5_NO_POSITION = "  92" + " " * 150  # a non-stellar entry: blank RA


def _radec_rad(h, m, s, sign, d, am, asec):
    ra = np.deg2rad(15.0 * (h + m / 60.0 + s / 3600.0))
    dec = np.deg2rad(sign * (d + am / 60.0 + asec / 3600.0))
    return ra, dec


@pytest.fixture(scope="module")
def cat():
    return load_catalog()


def test_hr1_spot_check(cat):
    # README of V/50: HR 1 is at RA 00h05m09.9s, Dec +45°13'45", V = 6.70
    i = cat.index_of_hr(1)
    ra, dec = _radec_rad(0, 5, 9.9, +1, 45, 13, 45)
    assert cat.hr[i] == 1
    assert cat.ra_rad[i] == pytest.approx(ra, abs=0.01 * ARCSEC_RAD)
    assert cat.dec_rad[i] == pytest.approx(dec, abs=0.01 * ARCSEC_RAD)
    assert cat.vmag[i] == np.float32(6.70)
    assert cat.pm_ra_arcsec_per_yr[i] == pytest.approx(-0.012, abs=1e-12)
    assert cat.pm_dec_arcsec_per_yr[i] == pytest.approx(-0.018, abs=1e-12)


def test_sirius_is_the_brightest_star(cat):
    # HR 2491 (alpha CMa): RA 06h45m08.9s, Dec -16°42'58", V = -1.46
    i = cat.index_of_hr(2491)
    ra, dec = _radec_rad(6, 45, 8.9, -1, 16, 42, 58)
    assert cat.ra_rad[i] == pytest.approx(ra, abs=0.01 * ARCSEC_RAD)
    assert cat.dec_rad[i] == pytest.approx(dec, abs=0.01 * ARCSEC_RAD)
    assert cat.vmag[i] == np.float32(-1.46)
    assert int(cat.hr[np.argmin(cat.vmag)]) == 2491
    np.testing.assert_allclose(cat.unit_icrf[i], radec_to_unit(ra, dec), atol=1e-12)


def test_star_count_and_ids(cat):
    assert len(cat) == 9096
    assert cat.hr.dtype == np.uint32 and cat.vmag.dtype == np.float32
    assert cat.unit_icrf.shape == (9096, 3) and cat.unit_icrf.dtype == np.float64
    assert np.all(np.diff(cat.hr.astype(np.int64)) > 0)
    assert cat.hr.min() >= 1 and cat.hr.max() <= 9110
    assert np.all(np.isfinite(cat.vmag))
    assert -1.5 < float(cat.vmag.min()) and float(cat.vmag.max()) < 8.0


def test_unit_vectors(cat):
    norms = np.linalg.norm(cat.unit_icrf, axis=1)
    assert np.max(np.abs(norms - 1.0)) < 1e-14
    np.testing.assert_allclose(cat.unit_icrf, radec_to_unit(cat.ra_rad, cat.dec_rad), atol=0)
    assert np.all((cat.ra_rad >= 0) & (cat.ra_rad < 2 * np.pi))
    assert np.all(np.abs(cat.dec_rad) <= np.pi / 2)


def test_catalog_is_cached_and_read_only(cat):
    assert load_catalog() is cat
    with pytest.raises(ValueError):
        cat.unit_icrf[0, 0] = 0.0
    with pytest.raises(ValueError):
        cat.vmag[0] = 0.0


def _brute_force_cone(cat, b, half_angle_rad, limit):
    b = np.asarray(b, float) / np.linalg.norm(b)
    inside = (cat.unit_icrf @ b >= np.cos(half_angle_rad)) & (cat.vmag <= np.float32(limit))
    idx = np.flatnonzero(inside)
    return idx[np.lexsort((cat.hr[idx], cat.vmag[idx]))]


def test_cone_matches_brute_force(cat):
    rng = np.random.default_rng(20131114)
    boresights = rng.standard_normal((25, 3))
    sirius = cat.unit_icrf[cat.index_of_hr(2491)]
    boresights = np.vstack([boresights, [0, 0, 1], [0, 0, -1], sirius])
    n_nonempty = 0
    for b in boresights:
        for half_deg in (1.0, 8.5, 30.0):
            for limit in (3.0, 6.0, 9.0):
                got = cat.cone(b, np.deg2rad(half_deg), limit)
                want = _brute_force_cone(cat, b, np.deg2rad(half_deg), limit)
                np.testing.assert_array_equal(got, want)
                n_nonempty += got.size > 0
    assert n_nonempty > 150  # the comparison is not vacuous


def test_cone_is_brightest_first_and_inside(cat):
    b = cat.unit_icrf[cat.index_of_hr(2491)]
    idx = cat.cone(b, np.deg2rad(8.5), 6.0)
    assert idx.size > 20 and int(cat.hr[idx[0]]) == 2491
    assert np.all(np.diff(cat.vmag[idx]) >= 0)
    assert np.all(cat.unit_icrf[idx] @ b >= np.cos(np.deg2rad(8.5)))
    assert np.all(cat.vmag[idx] <= 6.0)


def test_cone_whole_sky(cat):
    idx = cat.cone([1.0, 0.0, 0.0], np.pi, 99.0)
    assert idx.size == len(cat)


def test_cone_magnitude_limit_is_inclusive(cat):
    i = cat.index_of_hr(1)  # V = 6.70 exactly as tabulated
    assert i in set(cat.cone(cat.unit_icrf[i], np.deg2rad(0.01), 6.70).tolist())
    assert i not in set(cat.cone(cat.unit_icrf[i], np.deg2rad(0.01), 6.69).tolist())


@pytest.mark.parametrize(
    "args, match",
    [
        (([0.0, 0.0], 0.1, 6.0), "shape \\(3,\\)"),
        (([0.0, 0.0, 0.0], 0.1, 6.0), "non-zero"),
        (([0.0, 0.0, np.nan], 0.1, 6.0), "finite"),
        (([0.0, 0.0, 1.0], 0.0, 6.0), "half_angle_rad"),
        (([0.0, 0.0, 1.0], 4.0, 6.0), "half_angle_rad"),
        (([0.0, 0.0, 1.0], 0.1, np.inf), "magnitude_limit"),
    ],
)
def test_cone_rejects_bad_arguments(cat, args, match):
    with pytest.raises(ValueError, match=match):
        cat.cone(*args)


def test_index_of_unknown_hr(cat):
    with pytest.raises(KeyError, match="HR 92"):
        cat.index_of_hr(92)  # a non-stellar entry without a position


def test_csv_header_documents_source_and_columns():
    text = (resources.files("startracker_align.core").joinpath("data")
            .joinpath("bsc5_compact.csv").read_text(encoding="ascii"))
    comments = [ln for ln in text.splitlines() if ln.startswith("#")]
    header = "\n".join(comments)
    assert "Yale Bright Star Catalogue" in header and "V/50" in header
    assert "tools/make_catalog.py" in header and "J2000" in header
    for col in CATALOG_COLUMNS:
        assert col in header
    first_data_line = text.splitlines()[len(comments)]
    assert tuple(first_data_line.split(",")) == CATALOG_COLUMNS


def _load_make_catalog():
    path = Path(__file__).resolve().parents[1] / "tools" / "make_catalog.py"
    spec = importlib.util.spec_from_file_location("make_catalog", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_make_catalog_parses_fixed_width_lines(tmp_path):
    tool = _load_make_catalog()
    rows = tool.parse_bsc5([BSC5_HR1, BSC5_NO_POSITION, BSC5_HR2491])
    assert [r[0] for r in rows] == [1, 2491]  # the blank-RA entry is skipped
    hr, ra_deg, dec_deg, vmag, pm_ra, pm_dec = rows[1]
    assert ra_deg == pytest.approx(15.0 * (6 + 45 / 60 + 8.9 / 3600), abs=1e-12)
    assert dec_deg == pytest.approx(-(16 + 42 / 60 + 58 / 3600), abs=1e-12)
    assert (vmag, pm_ra, pm_dec) == (-1.46, -0.553, -1.205)
    out = tmp_path / "cat.csv"
    tool.write_csv(rows, out)
    lines = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")]
    assert lines[0] == ",".join(CATALOG_COLUMNS)
    assert lines[1] == "1,1.2912500,45.2291667,6.70,-0.012,-0.018"
    # the bundled CSV was produced by this tool: its HR 1 and HR 2491 rows are identical
    bundled = (resources.files("startracker_align.core").joinpath("data")
               .joinpath("bsc5_compact.csv").read_text(encoding="ascii")).splitlines()
    assert lines[1] in bundled and lines[2] in bundled


def test_make_catalog_rejects_malformed_line():
    tool = _load_make_catalog()
    bad = BSC5_HR1[:83] + "?" + BSC5_HR1[84:]  # Dec sign replaced
    with pytest.raises(ValueError, match="line 1: expected Dec sign"):
        tool.parse_bsc5([bad])
