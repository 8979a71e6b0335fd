"""Table IV comes out of the simulated loop (no formula adds the times up)."""

import pytest

from edgec.runtime import TABLE_IV_PROFILES, TEDA, Synchronous
from edgec.runtime.table4 import run_profile, table_iv


def test_table_iv_rows_match_the_paper():
    rows = {(r["platform"], r["scheduler"]): r for r in table_iv(steps=200)}
    assert rows[("X5", "Synchronous")]["total"] == pytest.approx(0.161, abs=1e-3)
    assert rows[("X5", "TEDA")]["total"] == pytest.approx(0.041, abs=1e-3)
    assert rows[("PC", "Synchronous")]["total"] == pytest.approx(0.066, abs=1e-3)
    teda = rows[("X5", "TEDA")]
    assert teda["t1"] == pytest.approx(0.017) and teda["t2"] == pytest.approx(0.103)
    assert teda["underruns"] == 0


def test_teda_drops_d_actions_per_chunk_on_x5():
    # 0.120 s of prediction over 0.041 s steps: D = 3 steps pass per prediction
    row = run_profile(TABLE_IV_PROFILES["X5"], TEDA(), steps=41)
    assert row["dropped_actions"] == 3 * ((41 - 1) // 3)


def test_synchronous_with_n_actions_amortises_inference():
    row = run_profile(TABLE_IV_PROFILES["X5"], Synchronous(actions_per_inference=5), steps=100)
    assert row["total"] == pytest.approx(0.041 + 0.120 / 5, abs=1e-6)
