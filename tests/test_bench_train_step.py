"""bench/train_step.py: both memory formats run the same nets and report their step times."""

from __future__ import annotations

import json

import pytest

from tests.bench_scripts import load_bench


def test_train_step_reports_both_formats_for_every_case(capsys):
    pytest.importorskip("torch")
    bench = load_bench("train_step")
    assert bench.main(["--steps", "1", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out["cases_ms"]) == set(bench.CASES)
    for case in out["cases_ms"].values():
        assert case["nchw"]["median"] > 0 and case["nhwc"]["median"] > 0
        assert case["ratio_nchw_over_nhwc"] == pytest.approx(case["nchw"]["median"] / case["nhwc"]["median"],
                                                             rel=0.01)


def test_train_step_formats_compute_the_same_step():
    """NHWC is a layout, not another net: from the same weights and inputs both formats give the
    same loss and the same gradients to float32 rounding. NHWC's batch-norm sums are the less
    exact (against a float64 run: up to 4e-3 of a layer's largest gradient, NCHW 3e-6), so the
    bound is 1 % of it; a wrong layout would be off by the gradient's own size. (Weights after
    an AdamW step are not compared: its first step, about lr x the gradient's sign, turns a
    rounding difference in a near-zero gradient into a full step.)"""
    torch = pytest.importorskip("torch")
    bench = load_bench("train_step")
    make_net, make_inputs, loss_fn = bench.CASES["verifier_crops_256"]()
    torch.set_num_threads(1)
    results = []
    for fmt in (torch.contiguous_format, torch.channels_last):
        net = make_net().to(memory_format=fmt).train()
        loss = loss_fn(net(*make_inputs(fmt)))
        loss.backward()
        results.append((float(loss), [p.grad.contiguous().clone() for p in net.parameters()]))
    (l0, g0), (l1, g1) = results
    assert l0 == pytest.approx(l1, rel=1e-5)
    for a, b in zip(g0, g1, strict=True):
        assert float((a - b).abs().max()) <= 1e-2 * float(a.abs().max()) + 1e-9
