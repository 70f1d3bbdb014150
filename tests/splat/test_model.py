"""The model: LDL^T label covariances, wrapped label differences, the reflectance rate, save/load."""

from __future__ import annotations

import pytest
import torch

from ptl_core.splat.model import (
    ModelFileError,
    ldl_matrices,
    ldl_precision_times,
    ldl_solve_norm,
    load_model,
    save_model,
    wrapped_difference,
)


def test_ldl_gives_positive_definite_covariances_and_matching_norms():
    g = torch.Generator().manual_seed(0)
    n, k = 50, 4
    lower = torch.randn(n, k * (k - 1) // 2, generator=g, dtype=torch.float64) * 2
    diag = torch.exp(torch.randn(n, k, generator=g, dtype=torch.float64))
    cov, prec = ldl_matrices(lower, diag)
    assert torch.linalg.eigvalsh(cov).min() > 0
    assert torch.allclose(cov @ prec, torch.eye(k, dtype=torch.float64).expand(n, k, k), atol=1e-8)
    assert (cov - torch.diag_embed(torch.diagonal(cov, dim1=1, dim2=2))).abs().max() > 0.1  # really full
    dl = torch.randn(n, k, generator=g, dtype=torch.float64)
    expected = torch.einsum("ni,nij,nj->n", dl, prec, dl)
    assert torch.allclose(ldl_solve_norm(dl, lower, diag), expected, rtol=1e-9)


def test_wrapped_label_differences():
    periodic = torch.tensor([False, True])
    a = torch.tensor([[0.95, 0.95]])
    b = torch.tensor([[0.05, 0.05]])
    d = wrapped_difference(a, b, periodic)
    assert torch.allclose(d, torch.tensor([[0.9, -0.1]]), atol=1e-6)
    assert torch.allclose(wrapped_difference(b, a, periodic), torch.tensor([[-0.9, 0.1]]), atol=1e-6)


def test_ldl_precision_times_matches_the_explicit_precision():
    g = torch.Generator().manual_seed(3)
    n, k = 6, 4
    dl = torch.randn(n, k, generator=g, dtype=torch.float64)
    lower = torch.randn(n, k * (k - 1) // 2, generator=g, dtype=torch.float64)
    diag = torch.rand(n, k, generator=g, dtype=torch.float64) + 0.1
    _, prec = ldl_matrices(lower, diag)
    assert torch.allclose(ldl_precision_times(dl, lower, diag), (prec @ dl[:, :, None])[..., 0], atol=1e-10)


def test_reflectance_rate_is_the_time_derivative_of_reflectance(shadow_fit):
    model = shadow_fit[0]
    with torch.no_grad():
        out = model.render([0.4], [0.4, 0.5, 0.4, 0.3], reflectance_rate=True)
        eps = 1e-3
        hi = model.render([0.4 + eps], [0.4, 0.5, 0.4, 0.3])["reflectance"]
        lo = model.render([0.4 - eps], [0.4, 0.5, 0.4, 0.3])["reflectance"]
        plain = model.render([0.4], [0.4, 0.5, 0.4, 0.3])
    numeric = (hi - lo) / (2 * eps)
    assert torch.allclose(out["reflectance"], plain["reflectance"], atol=1e-6)
    scale = float(numeric.abs().max())
    assert scale > 0
    assert float((out["reflectance_rate"] - numeric).abs().max()) < 0.02 * scale


def test_save_load_round_trip(shadow_fit, tmp_path):
    model, tr, _, _ = shadow_fit
    path = tmp_path / "model.pt"
    save_model(model, path, project_id="p1")
    again = load_model(path, project_id="p1")
    with torch.no_grad():
        a = model.render(tr.reflectance_labels[3], tr.shading_labels[3])
        b = again.render(tr.reflectance_labels[3], tr.shading_labels[3])
    for key in ("image", "reflectance", "shading"):
        assert torch.equal(a[key], b[key])
    with pytest.raises(ModelFileError, match="another project"):
        load_model(path, project_id="p2")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(ModelFileError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")



def test_package_relight_is_the_function_whatever_was_imported_first():
    # A submodule named like a package attribute shadows it once imported; the sweep helpers live in
    # ``relighting`` so ``from ptl_core.splat import relight`` stays the function.
    import subprocess
    import sys

    code = ("import ptl_core.splat.relighting\n"
            "from ptl_core.splat import relight\n"
            "import ptl_core.splat as s\n"
            "assert callable(relight) and relight.__module__ == 'ptl_core.splat.relighting', relight\n"
            "assert s.relight is relight\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
