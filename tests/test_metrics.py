"""Segmentation/localisation metrics against a plain NumPy loop and hand-computed cases."""

import numpy as np
import jax.numpy as jnp
import pytest

from mreg import metrics


def _reference(prob, label, mask=None, t=0.5):
    """Per-image metrics with explicit Python loops over pixels (independent of mreg.metrics)."""
    out = []
    for b in range(prob.shape[0]):
        c = dict(tp=0.0, fp=0.0, fn=0.0, tn=0.0, wtp=0.0, wfp=0.0, wfn=0.0, wtn=0.0)
        for idx in np.ndindex(prob.shape[1:]):
            if mask is not None and not mask[b][idx]:
                continue
            p, l = float(prob[b][idx]), bool(label[b][idx] > 0.5)
            if p > t:
                key, w = ("tp" if l else "fp"), p
            else:
                key, w = ("fn" if l else "tn"), 1.0 - p
            c[key] += 1.0
            c["w" + key] += w
        r = {}
        for pre, (tp, fp, fn, tn) in (("", (c["tp"], c["fp"], c["fn"], c["tn"])),
                                      ("weighted_", (c["wtp"], c["wfp"], c["wfn"], c["wtn"]))):
            tot = tp + fp + fn + tn
            r[pre + "pa"] = (tp + tn) / tot if tot else 1.0
            r[pre + "iou"] = tp / (tp + fp + fn) if tp + fp + fn else 1.0
            r[pre + "precision"] = tp / (tp + fp) if tp + fp else 1.0
            r[pre + "recall"] = tp / (tp + fn) if tp + fn else 1.0
            for k, v in (("tp", tp), ("fp", fp), ("fn", fn), ("tn", tn)):
                r[pre + k] = v / tot if tot else 0.0
        out.append(r)
    return {k: np.array([o[k] for o in out]) for k in out[0]}


@pytest.mark.parametrize("with_mask", [False, True])
def test_against_numpy_reference_random(with_mask):
    rng = np.random.default_rng(0)
    B, H, W = 5, 9, 11
    prob = rng.uniform(size=(B, H, W)).astype(np.float32)
    prob[0, 0, :3] = 0.5  # exactly at the threshold: negative
    label = (rng.uniform(size=(B, H, W)) < 0.3)
    mask = rng.uniform(size=(B, H, W)) > 0.2 if with_mask else None
    got = metrics.segmentation_metrics(jnp.asarray(prob), jnp.asarray(label),
                                 None if mask is None else jnp.asarray(mask))
    ref = _reference(prob, label, mask)
    assert set(got) == set(ref)
    for k in ref:
        np.testing.assert_allclose(np.asarray(got[k]), ref[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # the convenience functions agree
    np.testing.assert_allclose(np.asarray(metrics.weighted_iou(prob, label, mask)), ref["weighted_iou"], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.weighted_pa(prob, label, mask)), ref["weighted_pa"], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.iou(prob, label, mask)), ref["iou"], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.pa(prob, label, mask)), ref["pa"], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.precision(prob, label, mask)), ref["precision"], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(metrics.recall(prob, label, mask)), ref["recall"], rtol=1e-5)


def test_hand_computed_2x2():
    # (0,0) TP weight .9; (0,1) FN weight .6; (1,0) FP weight .6; (1,1) TN weight .8
    prob = jnp.array([[[0.9, 0.4], [0.6, 0.2]]])
    label = jnp.array([[[1, 1], [0, 0]]], jnp.uint8)
    m = metrics.segmentation_metrics(prob, label)
    np.testing.assert_allclose(m["weighted_pa"], [1.7 / 2.9], rtol=1e-6)
    np.testing.assert_allclose(m["weighted_iou"], [0.9 / 2.1], rtol=1e-6)
    np.testing.assert_allclose(m["pa"], [0.5])
    np.testing.assert_allclose(m["iou"], [1 / 3], rtol=1e-6)
    np.testing.assert_allclose(m["precision"], [0.5])
    np.testing.assert_allclose(m["recall"], [0.5])
    np.testing.assert_allclose(m["weighted_precision"], [0.9 / 1.5], rtol=1e-6)
    np.testing.assert_allclose(m["weighted_recall"], [0.9 / 1.5], rtol=1e-6)
    np.testing.assert_allclose([m["tp"][0], m["fp"][0], m["fn"][0], m["tn"][0]], [0.25] * 4)
    np.testing.assert_allclose([m["weighted_tp"][0], m["weighted_fp"][0], m["weighted_fn"][0],
                                m["weighted_tn"][0]], np.array([0.9, 0.6, 0.6, 0.8]) / 2.9, rtol=1e-6)
    # masking out the FP pixel
    mask = jnp.array([[[1, 1], [0, 1]]], bool)
    mm = metrics.segmentation_metrics(prob, label, mask)
    np.testing.assert_allclose(mm["weighted_pa"], [1.7 / 2.3], rtol=1e-6)
    np.testing.assert_allclose(mm["weighted_iou"], [0.9 / 1.5], rtol=1e-6)
    np.testing.assert_allclose(mm["pa"], [2 / 3], rtol=1e-6)
    np.testing.assert_allclose(mm["iou"], [0.5])
    np.testing.assert_allclose(mm["precision"], [1.0])


def test_perfect_and_empty_cases():
    label = jnp.array([[[1, 0], [0, 0]], [[0, 0], [0, 0]]], jnp.float32)
    m = metrics.segmentation_metrics(label, label)  # binary prediction equal to the label
    for k in ("pa", "iou", "precision", "recall", "weighted_pa", "weighted_iou"):
        np.testing.assert_allclose(m[k], [1.0, 1.0], err_msg=k)
    # predicting all negative on an image with a femur: IoU 0, recall 0, precision 1 (no FP)
    z = metrics.segmentation_metrics(jnp.zeros((1, 2, 2)), label[:1])
    np.testing.assert_allclose([z["iou"][0], z["recall"][0], z["precision"][0]], [0.0, 0.0, 1.0])
    # nothing counted
    e = metrics.segmentation_metrics(jnp.full((1, 2, 2), 0.7), label[:1], jnp.zeros((1, 2, 2), bool))
    np.testing.assert_allclose([e["pa"][0], e["iou"][0], e["tp"][0], e["weighted_pa"][0]], [1, 1, 0, 1])
    # eqs. 4/6 weigh errors by confidence: with no misclassified pixel both weighted scores are 1
    # whatever the confidence; a confident false positive costs more than a hesitant one
    soft = metrics.segmentation_metrics(jnp.array([[[0.6, 0.4], [0.4, 0.4]]]), label[:1])
    np.testing.assert_allclose([soft["weighted_iou"][0], soft["weighted_pa"][0]], [1.0, 1.0])
    hesitant = metrics.segmentation_metrics(jnp.array([[[0.9, 0.51], [0.1, 0.1]]]), label[:1])
    confident = metrics.segmentation_metrics(jnp.array([[[0.9, 0.99], [0.1, 0.1]]]), label[:1])
    np.testing.assert_allclose(hesitant["iou"], confident["iou"])
    np.testing.assert_allclose(hesitant["weighted_iou"], [0.9 / 1.41], rtol=1e-6)
    np.testing.assert_allclose(confident["weighted_iou"], [0.9 / 1.89], rtol=1e-6)


def test_localisation_error():
    pred = jnp.array([[10.0, 20.0], [0.0, 0.0]])
    tgt = jnp.array([[13.0, 24.0], [0.0, 0.0]])
    np.testing.assert_allclose(metrics.localisation_error_px(pred, tgt), [5.0, 0.0])
    with pytest.raises(metrics.MetricError, match="must both be"):
        metrics.localisation_error_px(pred, tgt[:, :1])


def test_summarize():
    s = metrics.summarize({"iou": np.array([0.5, 1.0, 0.75]), "e": [np.array([1.0]), np.array([2.0, 3.0])]})
    assert s["n_images"] == 3
    np.testing.assert_allclose([s["iou"], s["iou_sd"]], [0.75, np.std([0.5, 1.0, 0.75], ddof=1)])
    np.testing.assert_allclose([s["e"], s["e_sd"]], [2.0, 1.0])
    with pytest.raises(metrics.MetricError, match="non-finite"):
        metrics.summarize({"x": np.array([np.nan])})


def test_shape_errors():
    with pytest.raises(metrics.MetricError, match="does not match"):
        metrics.segmentation_metrics(jnp.zeros((2, 3, 3)), jnp.zeros((2, 3, 4)))
    with pytest.raises(metrics.MetricError, match="batch axis"):
        metrics.segmentation_metrics(jnp.zeros((3,)), jnp.zeros((3,)))
