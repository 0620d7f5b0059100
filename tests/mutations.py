"""The fixed list of deliberate bugs that ``tests/mutation_check.py`` (``make mutation-check``) applies, one at a
time, to a scratch copy of the tree.

Each :class:`Mutation` names the file (relative to the repository root), the exact source text ``old``, which
must occur exactly once in that file (the runner refuses the list otherwise, naming the entry: when the code
under a mutation changes, the entry is rewritten, not silently skipped), its replacement ``new``, a one-line
description of the bug, and the pytest node ids that must catch it (fail) while passing on the unmutated
tree. Every entry is a small, realistic slip: an off-by-one, swapped axes, a wrong sign, a transposed matrix,
a dropped mask, a mean for a sum, an epsilon off by orders of magnitude, an inverted comparison, or a stage
wired to the wrong data. The node ids are the fast unit tests that check the code against an independent
computation; a test module is named whole only where its tests are still being written.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Mutation:
    """One deliberate bug: replace ``old`` (exactly once in ``file``) by ``new``; ``tests`` must then fail."""

    id: str
    file: str
    old: str
    new: str
    bug: str
    tests: tuple[str, ...]


GEOMETRY = "tests/common/test_geometry.py"
LOSSES = "tests/trainer/test_losses.py"
WCT = "tests/stylegen/test_wct.py"
SPN = "tests/stylegen/test_spn.py"
SHARDS = "tests/common/data/test_shards.py"
FUSION = "tests/trainer/test_fusion.py"
METRICS = "tests/trainer/test_metrics.py"

MUTATIONS: tuple[Mutation, ...] = (
    # ------------------------------------------------------------------------------------------- geometry
    Mutation(
        "geometry-normalize-width",
        "common/geometry.py",
        "uv[..., 0] / ((width - 1) / 2) - 1",
        "uv[..., 0] / (width / 2) - 1",
        "grid normalisation off by one: W / 2 instead of (W - 1) / 2 (align_corners=False's scale)",
        (f"{GEOMETRY}::test_normalize_pixels_formula", f"{GEOMETRY}::test_warp_by_depth_against_per_pixel_loop"),
    ),
    Mutation(
        "geometry-project-rotation-transposed",
        "common/geometry.py",
        "cam = torch.matmul(extrinsic[:, :3, :3], points) + extrinsic[:, :3, 3:4]",
        "cam = torch.matmul(extrinsic[:, :3, :3].mT, points) + extrinsic[:, :3, 3:4]",
        "project applies the transposed (camera -> world) rotation",
        (f"{GEOMETRY}::test_project_against_per_point_loop",),
    ),
    Mutation(
        "geometry-backproject-translation-sign",
        "common/geometry.py",
        "torch.linalg.solve(rot, cam - trans)",
        "torch.linalg.solve(rot, cam + trans)",
        "backproject adds the translation instead of subtracting it",
        (f"{GEOMETRY}::test_backproject_against_per_pixel_loop_and_round_trip",),
    ),
    Mutation(
        "geometry-homography-order",
        "common/geometry.py",
        "proj = torch.matmul(src_proj, torch.inverse(ref_proj))",
        "proj = torch.matmul(torch.inverse(ref_proj), src_proj)",
        "plane-sweep homography composes the projections in the wrong order",
        (f"{GEOMETRY}::test_homography_warp_against_per_pixel_loop",),
    ),
    Mutation(
        "geometry-warp-mask-drops-z",
        "common/geometry.py",
        "valid = (z > 1e-6) & (u >= -tol)",
        "valid = (u >= -tol)",
        "warp_by_depth's mask drops the in-front-of-the-source test",
        (f"{GEOMETRY}::test_warp_by_depth_mask_needs_the_point_in_front_of_the_source",),
    ),
    # --------------------------------------------------------------------------------------------- losses
    Mutation(
        "losses-sup-mask-dropped",
        "trainer/losses.py",
        "valid = mask > 0.5",
        "valid = mask > -0.5",
        "L_sup's validity mask dropped: every pixel counts",
        (f"{LOSSES}::test_supervised_l2_is_eq2_per_pixel",),
    ),
    Mutation(
        "losses-photo-mean-over-channels",
        "trainer/losses.py",
        "(warped - ref_image).square().sum(1)[valid]",
        "(warped - ref_image).square().mean(1)[valid]",
        "L_photo averages the squared RGB difference over channels instead of summing (Eq. 5's ||.||^2)",
        (f"{LOSSES}::test_photometric_l2_is_eq5_per_pixel",),
    ),
    Mutation(
        "losses-ssim-c1-magnitude",
        "trainer/losses.py",
        "SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2",
        "SSIM_C1, SSIM_C2 = 0.01, 0.03**2",
        "SSIM constant C1 two orders of magnitude too large (K1 instead of K1^2)",
        (f"{LOSSES}::test_ssim_distance_is_the_3x3_window_formula",),
    ),
    Mutation(
        "losses-consistency-mean-over-depth",
        "trainer/losses.py",
        "return (log_p.exp() * (log_p - log_q)).sum(1).mean()",
        "return (log_p.exp() * (log_p - log_q)).mean(1).mean()",
        "L_consis averages the KL terms over the depth hypotheses instead of summing",
        (f"{LOSSES}::test_consistency_is_the_mean_pixel_kl_divergence",),
    ),
    Mutation(
        "losses-consistency-detach-inverted",
        "trainer/losses.py",
        "    if detach_clean:\n        log_p = log_p.detach()",
        "    if not detach_clean:\n        log_p = log_p.detach()",
        "L_consis detaches the clean side exactly when asked not to",
        (f"{LOSSES}::test_consistency_gradient_reaches_the_clean_side_only_when_asked",),
    ),
    # ------------------------------------------------------------------------------------------------ WCT
    Mutation(
        "wct-covariance-biased",
        "stylegen/wct.py",
        "cov = torch.bmm(centred, centred.mT).double() / (n - 1)",
        "cov = torch.bmm(centred, centred.mT).double() / n",
        "feature covariance divided by N instead of N - 1",
        (f"{WCT}::test_float64_decomposition_on_an_ill_conditioned_content",),
    ),
    Mutation(
        "wct-eigenvector-scaling-axis",
        "stylegen/wct.py",
        "return (e * scale.unsqueeze(-2)) @ e.mT",
        "return (e * scale.unsqueeze(-1)) @ e.mT",
        "matrix power scales the eigenvector rows instead of the columns (E D E^T transposed wrongly)",
        (f"{WCT}::test_unregularised_wct_matches_style_mean_and_covariance",),
    ),
    Mutation(
        "wct-ridge-dropped",
        "stylegen/wct.py",
        "whitening = _symmetric_power(cov + content_reg * eye, -0.5, eps)",
        "whitening = _symmetric_power(cov, -0.5, eps)",
        "content_reg's ridge never reaches the whitening",
        (f"{WCT}::test_regularised_wct_follows_the_documented_relation",),
    ),
    Mutation(
        "wct-bias-ignores-alpha",
        "stylegen/wct.py",
        "bias = alpha * (style.mean.double() - t @ mc.double())",
        "bias = style.mean.double() - t @ mc.double()",
        "the alpha blend leaves the style mean's shift at full strength",
        (f"{WCT}::test_alpha_blends_with_the_content",),
    ),
    Mutation(
        "wct-stm-fine-to-coarse",
        "stylegen/wct.py",
        "        for level in levels:\n            if level not in stats:",
        "        for level in sorted(levels):\n            if level not in stats:",
        "the STM runs its levels fine to coarse instead of in the given (coarse to fine) order",
        (f"{WCT}::test_stylize_composes_encode_transfer_decode_coarse_to_fine",),
    ),
    # ------------------------------------------------------------------------------------------------ SPN
    Mutation(
        "spn-scan-g1-neighbour",
        "stylegen/spn.py",
        "h_lo[t].addcmul_(g1_lo[t], h_hi[t - 1])",
        "h_lo[t].addcmul_(g1_lo[t], h_lo[t - 1])",
        "the scan's g1 reads the neighbour straight behind instead of the one at -1",
        (f"{SPN}::test_propagation_matches_per_pixel_loop",),
    ),
    Mutation(
        "spn-normalisation-without-abs",
        "stylegen/spn.py",
        "scale = g_s.abs().sum(dim=1).clamp_(min=1)",
        "scale = g_s.sum(dim=1).clamp_(min=1)",
        "the stability normalisation divides by the signed gate sum, not the sum of |g|",
        (f"{SPN}::test_propagation_matches_per_pixel_loop",),
    ),
    Mutation(
        "spn-merge-by-max",
        "stylegen/spn.py",
        "return propagate_directions(x, gates).mean(dim=0)",
        "return propagate_directions(x, gates).amax(dim=0)",
        "the four directions merged by their maximum instead of the mean",
        (f"{SPN}::test_propagation_matches_per_pixel_loop",),
    ),
    Mutation(
        "spn-bounded-gates-axis",
        "stylegen/spn.py",
        "scale = (1.0 - min_input_weight) / (1.0 + a.abs().sum(dim=2, keepdim=True))",
        "scale = (1.0 - min_input_weight) / (1.0 + a.abs().sum(dim=1, keepdim=True))",
        "bounded_gates sums |a| over the directions instead of the three gates of a direction",
        (f"{SPN}::test_bounded_gates_keep_the_input_weight_for_any_head_output",),
    ),
    Mutation(
        "spn-colour-map-order",
        "stylegen/spn.py",
        "a = power(flat_r, mean_r, 0.5) @ power(flat_i, mean_i, -0.5)",
        "a = power(flat_i, mean_i, -0.5) @ power(flat_r, mean_r, 0.5)",
        "the colour map multiplies colouring and whitening in the wrong order",
        (f"{SPN}::test_match_colour_gives_the_reference_mean_and_covariance",),
    ),
    Mutation(
        "spn-sparse-inside-bound",
        "stylegen/spn.py",
        "(u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)",
        "(u < width) & (v >= -0.5) & (v < height)",
        "the on-image test of sparse points bounds u, v by the image size, not the outer centre + 0.5",
        (f"{SPN}::test_sparse_points_count_within_half_a_pixel_of_the_outer_centres",),
    ),
    # --------------------------------------------------------------------------------------------- shards
    Mutation(
        "shards-variant-ignored",
        "common/data/shards.py",
        "shard, name = options[variant % len(options)]",
        "shard, name = options[0]",
        "ShardReader.get hands back the first style variant whatever variant is asked for",
        (f"{SHARDS}::test_round_trip_keys_and_attributes",),
    ),
    Mutation(
        "shards-cache-ignores-stat",
        "common/data/shards.py",
        "cached.get(name) == [*key, want]",
        "cached.get(name, [None])[-1] == want",
        "the verified-shards cache trusts a shard whose size or mtime changed since it was hashed",
        (f"{SHARDS}::test_a_shard_changed_after_verification_is_hashed_again",),
    ),
    Mutation(
        "shards-view-ids-reversed",
        "common/data/shards.py",
        'view_ids=tuple(int(v) for v in a["view_ids"])',
        'view_ids=tuple(int(v) for v in a["view_ids"][::-1])',
        "the reader returns a style sample's view ids in reverse order",
        (f"{SHARDS}::test_round_trip_keys_and_attributes",),
    ),
    # --------------------------------------------------------------------------------------------- fusion
    Mutation(
        "fusion-min-views-strict",
        "trainer/fusion.py",
        "return _count(consistent) >= config.min_consistent_views, consistent",
        "return _count(consistent) > config.min_consistent_views, consistent",
        "normal fusion needs one consistent source more than min_consistent_views",
        (f"{FUSION}::test_matches_per_pixel_reference",),
    ),
    Mutation(
        "fusion-average-misses-reference",
        "trainer/fusion.py",
        ".div_(_count(consistent).to(dtype).add_(1))",
        ".div_(_count(consistent).to(dtype).clamp_(min=1))",
        "the fused depth average divides by the sources alone, leaving the reference's own depth out of the count",
        (f"{FUSION}::test_matches_per_pixel_reference",),
    ),
    Mutation(
        "fusion-pixel-axes-swapped",
        "trainer/fusion.py",
        "u, v = (idx % w).to(dtype), (idx // w).to(dtype)",
        "v, u = (idx % w).to(dtype), (idx // w).to(dtype)",
        "a flat pixel index is split into column and row the wrong way round",
        (f"{FUSION}::test_matches_per_pixel_reference",),
    ),
    Mutation(
        "fusion-dynamic-top-level-dropped",
        "trainer/fusion.py",
        "for level in range(config.dynamic_min_level, min(top, need.shape[0]) + 1):",
        "for level in range(config.dynamic_min_level, min(top, need.shape[0])):",
        "dynamic fusion never tries its highest level (off by one in the level range)",
        (f"{FUSION}::test_matches_per_pixel_reference",),
    ),
    # -------------------------------------------------------------------------------------------- metrics
    Mutation(
        "metrics-threshold-strict",
        "trainer/metrics.py",
        "int((err <= t).sum())",
        "int((err < t).sum())",
        "a depth error exactly at a threshold no longer counts as within it",
        (f"{METRICS}::test_an_error_exactly_at_a_threshold_is_within_it",),
    ),
    Mutation(
        "metrics-gt-resize-axes-swapped",
        "trainer/metrics.py",
        "size = (pred.shape[1], pred.shape[0])",
        "size = (pred.shape[0], pred.shape[1])",
        "the GT depth is resized to (H, W) where cv2 expects (W, H)",
        (f"{METRICS}::test_depth_scene_pools_its_views_with_the_gt_resized",),
    ),
    Mutation(
        "metrics-accuracy-mask-dropped",
        "trainer/metrics.py",
        "gt_cloud.distances_from(pred_cloud, in_mask, outlier_cap)",
        "gt_cloud.distances_from(pred_cloud, None, outlier_cap)",
        "DTU accuracy ignores the observation mask",
        (f"{METRICS}::test_dtu_against_brute_force_with_mask_and_plane",),
    ),
    Mutation(
        "metrics-dtu-corner-sign",
        "trainer/metrics.py",
        "return ObservationMask(bb[0] - res / 2, res, mask, plane)",
        "return ObservationMask(bb[0] + res / 2, res, mask, plane)",
        "DTU's voxel grid corner put half a voxel on the wrong side of BB(1,:)",
        (f"{METRICS}::test_dtu_mat_files_follow_the_matlab_indexing",),
    ),
    Mutation(
        "metrics-precision-recall-swapped",
        "trainer/metrics.py",
        "precision = 100.0 * float(np.mean(gt_cloud.distances_from(pred_cloud, None, tau) < tau))",
        "precision = 100.0 * float(np.mean(pred_cloud.distances_from(gt_cloud, None, tau) < tau))",
        "T&T precision measured from the GT points (recall's direction)",
        (f"{METRICS}::test_precision_recall_fscore_by_hand",),
    ),
    # ---------------------------------------------------------------------------- wiring (issue 25)
    Mutation(
        "loop-restore-loads-nothing",
        "trainer/loop.py",
        "    model.load_state_dict(saved.model, strict=True)\n"
        "    optimizer.load_state_dict(saved.optimizer)\n"
        "    if saved.scaler:\n"
        "        scaler.load_state_dict(saved.scaler)\n"
        "    restore_rng_states(saved.rng)\n"
        "    return RunState(saved.global_step, saved.skipped_total, saved.nonfinite_in_a_row)",
        "    return RunState()",
        "restore() checks the checkpoint but loads nothing: a resume silently restarts from step 0",
        ("tests/trainer/test_resume.py",),
    ),
    Mutation(
        "data-style-images-are-the-sample",
        "trainer/data.py",
        'sample["style_imgs"] = style_images(self.shards, sample, variant)',
        'sample["style_imgs"] = sample["imgs"].clone()',
        "LabeledSamples hands back the sample's own images as style_imgs (L_style trains on unstyled images)",
        ("tests/stylegen/test_style_data.py::test_the_objective_receives_the_dataset_files_and_the_shards_bytes",),
    ),
    Mutation(
        "predict-depth-mirrored",
        "trainer/predict.py",
        "write_pfm(paths.depth, depth)",
        "write_pfm(paths.depth, depth[:, ::-1])",
        "predict writes each depth map mirrored left-right",
        ("tests/trainer/test_predict.py::test_written_depth_and_confidence_equal_the_model_on_the_files",),
    ),
    Mutation(
        "render-resume-redoes-finished-shards",
        "stylegen/render_run.py",
        "            return list(f.keys()) == [job.name for job in jobs]",
        "            return list(f.keys()) == [job.name for job in jobs] and False",
        "a resumed render renders its finished shards again (work done twice, finished files replaced)",
        (
            "tests/stylegen/test_render.py::test_resume_renders_only_the_missing_shards_and_keeps_the_finished_ones_as_they_are",
        ),
    ),
    # ---------------------------------------------------------------- paper scale (issue 27)
    Mutation(
        "pi-loss-detaches-a-pass",
        "trainer/losses.py",
        "    return (first - second).square().mean()",
        "    return (first - second.detach()).square().mean()",
        "L_pi stops the gradient of its second pass (Eq. 1 has none)",
        ("tests/trainer/test_losses.py::test_pi_model_gradient_flows_through_both_passes",),
    ),
    Mutation(
        "pi-loss-first-stage",
        "trainer/losses.py",
        'first, second = (outputs[STAGES[-1]]["depth"] for outputs in (first_outputs, second_outputs))',
        'first, second = (outputs[STAGES[0]]["depth"] for outputs in (first_outputs, second_outputs))',
        "L_pi compares the coarsest stage's depths instead of the final ones",
        ("tests/trainer/test_losses.py::test_pi_model_loss_is_eq1_per_pixel_on_the_final_depths",),
    ),
    Mutation(
        "global-batch-ignores-processes",
        "trainer/schedule.py",
        "        per_micro = world_size * config.batch_size",
        "        per_micro = config.batch_size",
        "each process accumulates the whole global batch (N processes train N x 8)",
        ("tests/trainer/test_global_batch.py",),
    ),
    Mutation(
        "gt-cloud-keeps-invalid-pixels",
        "trainer/gt_cloud.py",
        '        return DepthView(sample["depth"]["stage3"].numpy(), dataset.camera(scene, view))',
        '        depth = sample["depth"]["stage3"].numpy()\n'
        "        return DepthView(np.where(depth > 0, depth, 1.0).astype(np.float32), dataset.camera(scene, view))",
        "the GT cloud fuses invalid GT pixels as depth 1 instead of leaving them out",
        ("tests/trainer/test_gt_cloud.py",),
    ),
)
