"""OpenSim's function classes: values and derivatives against OpenSim 4.6's own calcValue /
calcDerivative (tests/data/opensim/functions.json), plus analytic cases."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchmsk.io.xmltree import parse_xml
from torchmsk.model.functions import FunctionBank
from torchmsk.model.osim import _Reader
from torchmsk.model.spec import Constant, Linear, Multiplier, Polynomial, Spline

from conftest import REFERENCE

REF = json.loads((REFERENCE / "opensim" / "functions.json").read_text())


def _spec_from_xml(xml: str, tmp_path):
    path = tmp_path / "f.xml"
    path.write_text(xml)
    return _Reader(str(path), (), False).function(parse_xml(path))


@pytest.mark.parametrize("case", REF["functions"], ids=lambda c: c["name"])
def test_against_opensim(case, tmp_path):
    f = _spec_from_xml(case["xml"], tmp_path)
    bank = FunctionBank([f], [0])
    x = torch.tensor(case["x"], dtype=torch.float64)[:, None]
    value, d1, d2 = bank(x, order=2)
    assert np.allclose(value[:, 0].numpy(), case["value"], rtol=1e-10, atol=1e-12)
    # at a knot OpenSim takes the right segment's derivative, as we do; our segment choice is
    # half-open [x_k, x_k+1), so both sides agree for C1 functions
    assert np.allclose(d1[:, 0].numpy(), case["d1"], rtol=1e-8, atol=1e-10)
    if case.get("d2"):
        assert np.allclose(d2[:, 0].numpy(), case["d2"], rtol=1e-8, atol=1e-9)


def test_natural_cubic_spline_reads_as_simm():
    """OpenSim 4.6 loads a NaturalCubicSpline as a SimmSpline (reference xml_probe)."""
    probe = REF["xml_probe"]
    assert "SimmSpline" in json.dumps(probe)


def test_bank_many_functions_at_once():
    """Analytic: a bank of mixed functions evaluates each on its own input column."""
    fs = [Constant(2.0), Linear(3.0, -1.0), Polynomial((1.0, 0.0, -2.0)),
          Multiplier(Linear(1.0, 0.5), 2.0), Spline("piecewise_linear", (0.0, 1.0), (0.0, 2.0))]
    bank = FunctionBank(fs, [-1, 0, 1, 0, 1])
    q = torch.tensor([[0.5, 2.0], [-1.0, 0.25]], dtype=torch.float64)
    v, d = bank(q, order=1)
    x0, x1 = q[:, 0], q[:, 1]
    expect = torch.stack([torch.full_like(x0, 2.0), 3 * x0 - 1, x1 ** 2 - 2, 2 * (x0 + 0.5), 2 * x1], -1)
    dexpect = torch.stack([torch.zeros_like(x0), torch.full_like(x0, 3.0), 2 * x1,
                           torch.full_like(x0, 2.0), torch.full_like(x0, 2.0)], -1)
    assert torch.allclose(v, expect) and torch.allclose(d, dexpect)


def test_spline_interpolates_and_autograd_matches_analytic_derivative():
    x = (0.0, 0.3, 1.1, 1.5, 2.7)
    y = (0.0, 0.5, -0.2, 0.9, 0.1)
    bank = FunctionBank([Spline("simm", x, y)], [0])
    xs = torch.tensor(x, dtype=torch.float64)[:, None]
    assert torch.allclose(bank(xs)[0][:, 0], torch.tensor(y, dtype=torch.float64), atol=1e-14)
    t = torch.linspace(-0.5, 3.0, 37, dtype=torch.float64)[:, None].requires_grad_()
    v, d1 = bank(t, order=1)
    g, = torch.autograd.grad(v.sum(), t)
    assert torch.allclose(g[:, 0], d1[:, 0])
