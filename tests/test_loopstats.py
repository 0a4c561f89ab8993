"""The loop's figures as the status reports them: the quantiles equal numpy.percentile's (the
cheaper arithmetic changes no number), and a vector with NaN or inf goes out as JSON can carry
it, as numpy.nan_to_num would have it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.loopstats import Recent
from agents.status import json_floats as _json_floats


@pytest.mark.parametrize("n", [1, 2, 3, 10, 1999, 2000, 5001])
def test_quantiles_are_numpys_linear_percentiles(n: int) -> None:
    r = Recent()
    for x in np.random.default_rng(n).exponential(0.01, n):
        r.append(float(x))
    want = np.percentile(r.values[:len(r)], [50, 99]) * 1e3
    assert r.quantiles_ms() == {"p50": round(float(want[0]), 3), "p99": round(float(want[1]), 3)}
    assert Recent().quantiles_ms() is None


def test_a_status_vector_is_finite_json_as_nan_to_num_makes_it() -> None:
    v = np.array([np.nan, np.inf, -np.inf, 1.5, -0.0, 3e38])
    got = _json_floats(v)
    assert got == [float(x) for x in np.nan_to_num(v)]
    json.loads(json.dumps(got, allow_nan=False))  # strict JSON: no NaN or Infinity in it
