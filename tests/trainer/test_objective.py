"""trainer.objective's step against an independent reference (trainer.pass_reference, shared with
bench.gpu_check): the four passes of Eq. 13 in turn (clean, augmented, style variant, labeled sample), each
with its own backward, computed from the model and the loss functions. At batch 1 the step batches them
(trainer.model.per_sample_batch_norm); either way it must give the same terms, parameter gradients and BatchNorm running statistics, float round-off apart (float64: float32
round-off of batched convolutions is visible in the gradients); and training must stay bit-deterministic on
the CPU."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from tests.base import SIZE
from trainer.augment import AugmentConfig, augment_views
from trainer.config import FitConfig
from trainer.losses import parse_terms, pi_model_loss, supervised_loss
from trainer.model import CascadeMVSNet
from trainer.objective import SemiSupervisedObjective, batches_labeled_passes, train_step
from trainer.pass_reference import dataset_micro_batches, sequential_reference

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize(
    ("text", "detach", "count", "batch", "batching"),
    [
        ("sup,photo,consis,style", True, 2, 1, "batched"),  # every term, two micro-batches accumulated
        ("photo,consis", False, 1, 1, "auto"),  # the gradient through the clean pass too
        ("consis", True, 1, 1, "auto"),  # the clean pass only a no-grad target
        ("sup,style", True, 1, 1, "batched"),
        ("sup,style", True, 1, 1, "sequential"),
        ("sup,photo,consis,style", True, 1, 2, "batched"),  # batch 2 per stream: each pass pools its own batch
        ("sup,photo,consis,style", True, 1, 1, "sequential"),  # one pass after the other
    ],
)
def test_batched_step_equals_four_sequential_passes(synth_root, text, detach, count, batch, batching):
    terms = parse_terms(text)
    config = dataclasses.replace(FitConfig(), consis_detach=detach, pass_batching=batching, batch_size=batch)
    batches = dataset_micro_batches(synth_root, count, torch.float64, batch, size=SIZE)
    torch.manual_seed(3)
    reference = CascadeMVSNet().double().train()
    batched = copy.deepcopy(reference)
    expected = sequential_reference(reference, terms, config, batches)

    objective = SemiSupervisedObjective(batched, terms, config, None)
    optimizer = torch.optim.SGD(batched.parameters(), lr=0.0)  # leaves the parameters and their .grad as they are
    result = train_step(objective, objective, optimizer, torch.amp.GradScaler("cpu", enabled=False), batches)

    assert not result.skipped and set(result.terms) == set(expected)
    for name, value in expected.items():
        assert result.terms[name] == pytest.approx(value, rel=1e-6, abs=1e-12), name
    for (name, a), b in zip(batched.named_parameters(), reference.parameters(), strict=True):
        if b.grad is None:  # a parameter no enabled term reaches (consis: stage 1 only)
            assert a.grad is None or not a.grad.any(), name
        else:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-6, atol=1e-9, msg=name)
    for (name, a), b in zip(batched.named_buffers(), reference.buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)  # running statistics, in pass order


def test_the_pi_group_is_eq1_over_two_augmented_passes_backpropagated_together(synth_root):
    """--terms sup,pi (the Pi-model baseline): the step's terms, gradients and running statistics against the
    passes written out here: the unlabeled sample under its two augmentations, every stage, L_pi of their
    final depths backpropagated through both, then the labeled sample's L_sup (float64)."""
    terms, config = parse_terms("sup,pi"), dataclasses.replace(FitConfig(), pi_weight=0.5)
    (micro,) = dataset_micro_batches(synth_root, 1, torch.float64, size=SIZE)
    unlabeled, labeled = micro.unlabeled, micro.labeled
    draws = [torch.Generator().manual_seed(side) for side in (10, 11)]
    views = torch.stack([augment_views(unlabeled["imgs"], AugmentConfig(), draw) for draw in draws])
    torch.manual_seed(3)
    reference = CascadeMVSNet().double().train()
    model = copy.deepcopy(reference)

    def run(imgs: torch.Tensor, batch: dict) -> dict:
        return reference(imgs, batch["proj_matrices"], batch["depth_values"])

    pi = pi_model_loss(run(views[0], unlabeled), run(views[1], unlabeled))
    (0.5 * pi).backward()
    outputs = run(labeled["imgs"], labeled)
    sup, _ = supervised_loss(outputs, labeled["depth"], labeled["mask"], config.stage_weights, config.sup_kind)
    sup.backward()

    objective = SemiSupervisedObjective(model, terms, config, None)
    assert objective.groups() == ["pi", "sup"] and objective.last_group_uses_every_parameter()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
    result = train_step(
        objective,
        objective,
        optimizer,
        torch.amp.GradScaler("cpu", enabled=False),
        [dataclasses.replace(micro, pi_views=views)],
    )
    assert result.terms == pytest.approx({"sup": sup.item(), "pi": pi.item()}, rel=1e-9)
    assert result.total == pytest.approx(sup.item() + 0.5 * pi.item(), rel=1e-6)  # summed in float32
    for (name, a), b in zip(model.named_parameters(), reference.parameters(), strict=True):
        assert (a.grad is None) == (b.grad is None), name
        if b.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-6, atol=1e-9, msg=name)
    for (name, a), b in zip(model.named_buffers(), reference.buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)  # both augmented passes, then sup


def test_training_is_bit_deterministic_on_the_cpu(synth_root):
    terms, config = parse_terms("sup,photo,consis,style"), FitConfig()
    batches = dataset_micro_batches(synth_root, 1, torch.float32, size=SIZE)
    states = []
    for _ in range(2):
        torch.manual_seed(5)
        model = CascadeMVSNet().train()
        start = copy.deepcopy(model.state_dict())
        objective = SemiSupervisedObjective(model, terms, config, None)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
        scaler = torch.amp.GradScaler("cpu", enabled=False)
        for _ in range(3):
            assert not train_step(objective, objective, optimizer, scaler, batches).skipped
        states.append(model.state_dict())
    assert any(not torch.equal(start[key], value) for key, value in states[0].items())  # it trained
    for key, value in states[0].items():
        assert torch.equal(value, states[1][key]), key


def test_auto_pass_batching_batches_on_accelerators_and_small_cpu_images():
    cpu, meta = torch.device("cpu"), torch.device("meta")
    assert batches_labeled_passes("auto", cpu, (160, 128)) and not batches_labeled_passes("auto", cpu, (192, 128))
    assert batches_labeled_passes("auto", meta, (640, 512))
    assert batches_labeled_passes("batched", cpu, (640, 512)) and not batches_labeled_passes(
        "sequential", meta, (32, 32)
    )


def test_bf16_autocast_trains_on_the_cpu_near_float32(synth_root):
    """--amp bf16 on the CPU: the step runs its convolutions under autocast (the terms differ from float32's,
    so it is in effect) and stays near them (measured: 0.2-0.6% apart on this sample; bf16 keeps 8 mantissa
    bits), with finite float32 gradients on every parameter float32 reaches."""
    terms, config = parse_terms("sup,photo,consis,style"), FitConfig()
    batches = dataset_micro_batches(synth_root, 1, torch.float32, size=SIZE)
    torch.manual_seed(5)
    start = CascadeMVSNet().train()
    results, grads = {}, {}
    for dtype in (None, torch.bfloat16):
        model = copy.deepcopy(start)
        objective = SemiSupervisedObjective(model, terms, config, dtype)
        optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
        results[dtype] = train_step(
            objective, objective, optimizer, torch.amp.GradScaler("cpu", enabled=False), batches
        )
        grads[dtype] = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    full, half = results[None].terms, results[torch.bfloat16].terms
    assert set(full) == set(half) and full != half
    for name, value in full.items():
        assert half[name] == pytest.approx(value, rel=0.03), name
    assert set(grads[torch.bfloat16]) == set(grads[None])
    assert all(torch.isfinite(g).all() for g in grads[torch.bfloat16].values())
    assert all(g.dtype == torch.float32 for g in grads[torch.bfloat16].values())  # parameters stay float32
