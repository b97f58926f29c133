"""The contact log (``vascsim.harness.ContactLog``) selects the touching records of many steps at
once; a plain per-step selection written here is the reference, over random step sequences (NaN
clearances, margins, regions, native contacts, wires of different sizes, partial chunks)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vascsim.harness import RECORD_FIELDS, REGION_SHEATH, ContactLog, WallContacts


def _record(rng, step: int, p: int, margin: float) -> WallContacts:
    clear = rng.normal(0.0, 0.3, p)
    clear[rng.random(p) < 0.1] = np.nan
    dist = -clear - 0.2
    return WallContacts(
        step=step, time_s=step * 1e-3, point=np.arange(p), position_mm=rng.normal(0.0, 10.0, (p, 3)),
        normal=rng.normal(0.0, 1.0, (p, 3)), distance_mm=dist, clearance_mm=clear,
        penetration_mm=np.maximum(0.0, -np.nan_to_num(clear)), branch=rng.integers(-1, 5, p),
        segment=rng.integers(-1, 9, p), arclength_mm=rng.random(p) * 50.0,
        status=rng.integers(-1, 3, p).astype(np.int32), region=rng.integers(0, 4, p).astype(np.int8),
        native_force_n=rng.normal(0.0, 0.01, (p, 3)), native_count=(rng.random(p) < 0.1).astype(np.int32),
        applied_force_n=rng.normal(0.0, 0.01, (p, 3)), radius_mm=0.2, escaped=False, stable=True,
        margin_mm=margin)


def _reference(records) -> dict:
    """What the log holds, one step at a time."""
    rec = {f: [] for f in RECORD_FIELDS}
    out = {k: [] for k in ("step", "time_s", "step_time_s", "step_tip_mm", "step_contacts", "step_native_contacts",
                           "step_max_penetration_mm", "step_min_clearance_mm", "step_max_excursion_mm",
                           "step_record_offset")}
    n = 0
    for wc in records:
        walled = wc.region <= REGION_SHEATH
        sel = np.flatnonzero(walled & ((wc.clearance_mm < wc.margin_mm) | (wc.native_count > 0)))
        out["step_record_offset"].append(n)
        out["step_time_s"].append(wc.time_s)
        out["step_tip_mm"].append(wc.position_mm[-1])
        out["step_contacts"].append(len(sel))
        out["step_native_contacts"].append(int(wc.native_count.sum()))
        out["step_max_penetration_mm"].append(float(wc.penetration_mm.max()))
        out["step_min_clearance_mm"].append(float(np.nanmin(wc.clearance_mm[walled])) if walled.any()
                                            and not np.isnan(wc.clearance_mm[walled]).all() else np.nan)
        if walled.any():
            d = wc.distance_mm[walled]
            out["step_max_excursion_mm"].append(float(np.nanmax(d)) if not np.isnan(d).all() else np.nan)
        else:
            out["step_max_excursion_mm"].append(-np.inf)
        for f in RECORD_FIELDS:
            rec[f].append(getattr(wc, f)[sel])
        out["step"].append(np.full(len(sel), wc.step))
        out["time_s"].append(np.full(len(sel), wc.time_s))
        n += len(sel)
    ref = {f: np.concatenate(v) for f, v in rec.items()}
    ref["step"] = np.concatenate(out.pop("step"))
    ref["time_s"] = np.concatenate(out.pop("time_s"))
    for k, v in out.items():
        ref[k] = np.asarray(v, np.float64)
    ref["step_tip_mm"] = ref["step_tip_mm"].reshape(-1, 3)
    ref["step_record_offset"] = np.append(ref["step_record_offset"], n)
    return ref


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), steps=st.integers(1, 200), sizes=st.lists(st.integers(1, 12), min_size=1, max_size=3),
       margin=st.sampled_from([0.0, 0.3, -0.2]))
def test_chunked_log_equals_the_per_step_selection(seed, steps, sizes, margin):
    rng = np.random.default_rng(seed)
    records = [_record(rng, k + 1, sizes[(k // 37) % len(sizes)], margin) for k in range(steps)]
    log = ContactLog()
    half = steps // 2
    for wc in records[:half]:
        log.add(wc)
    assert log.records == int(_reference(records[:half])["step_record_offset"][-1]) if half else log.records == 0
    for wc in records[half:]:
        log.add(wc)
    got, ref = log.arrays(), _reference(records)
    assert set(got) == set(ref)
    for k, v in ref.items():
        np.testing.assert_array_equal(got[k], v.astype(got[k].dtype), err_msg=k)
    assert log.records == len(ref["step"])
    vessel = ref["penetration_mm"][ref["region"] == 0]
    exp = (float(vessel.max()), float(np.percentile(vessel, 95))) if len(vessel) else (0.0, 0.0)
    assert log.penetration_stats() == exp


def test_an_empty_log():
    a = ContactLog().arrays()
    assert a["step_record_offset"].tolist() == [0] and a["step_tip_mm"].shape == (0, 3)
    assert all(len(a[f]) == 0 for f in RECORD_FIELDS)
