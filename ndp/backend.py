"""The ``ndp`` back-end plugin: fits a Neural Deformation Pyramid to a pair (and its correspondences).

Registered in ``pyproject.toml`` as ``[project.entry-points."nonrigid.backends"] ndp =
"ndp.backend:NDPBackend"`` and built by ``nonrigid.registry`` as
``NDPBackend(options, device=..., seed=...)``.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Optional

import torch

from nonrigid.devices import synchronize
from nonrigid.errors import NumericalError
from nonrigid.types import Correspondences, Deformation, PointCloudPair

from .config import NDPConfig
from .optimizer import NDPOptimizer

__all__ = ["NDPBackend", "kept_fit"]


DEFAULT_CHAMFER_PRESET = "reference_consecutive"
DEFAULT_LANDMARK_PRESET = "robust"
USER_LANDMARK_PRESET = "chamfer_landmarks"


def _default_preset(has_correspondences: bool, user_landmarks_only: bool = False) -> str:
    if user_landmarks_only:
        return USER_LANDMARK_PRESET
    return DEFAULT_LANDMARK_PRESET if has_correspondences else DEFAULT_CHAMFER_PRESET


def _only_user_landmarks(correspondences: Optional[Correspondences]) -> bool:
    """True when every correspondence is a user landmark (the pipeline marks them ``meta["landmarks"]``: the last
    rows), i.e. there was no matcher."""
    if correspondences is None or not len(correspondences):
        return False
    return int(correspondences.meta.get("landmarks", 0) or 0) == len(correspondences)


def kept_fit(diagnostics: dict) -> Optional[str]:
    """Which fit the back-end's ``diagnostics`` (a deformation's, ``report.json``'s ``diagnostics.backend``) kept:
    "matched", "chamfer" or "refit" (the choice against chamfer-only, and the refit of a kept chamfer-only fit),
    "fallback" (too few trusted matches: chamfer-only without a choice), or None (no choice was made: no
    correspondences, the choice switched off, another back-end)."""
    selection = (diagnostics or {}).get("selection")
    if selection is not None:
        return selection.get("chosen")
    return "fallback" if (diagnostics or {}).get("fallback") else None


class NDPBackend:
    """Back-end ``ndp``: ``fit(pair, correspondences | None) -> Deformation`` (a fitted pyramid).

    Options are :class:`NDPConfig` fields plus an optional ``"preset"``. Without a preset the
    back-end picks ``reference_consecutive`` (chamfer NDP with the stall counter reset after
    progress: the lower median EPE on the cactus pair over seeds 0-2 than the exact reference rule,
    docs/NDP.md and docs/ndp_cactus.json; ``--set backend.preset=reference`` gives the reference's
    cumulative counter) when it gets no correspondences and ``robust`` (confidence-weighted
    Geman-McClure landmarks whose scale anneals over the pyramid, plus a truncated chamfer term for the
    parts the correspondences do not cover; docs/PRUNING.md) when it gets a ``Correspondences`` object, and
    ``chamfer_landmarks`` (the chamfer fit plus an l2 landmark term) when those are only the user's landmarks
    (``run --landmarks`` with ``--matcher none``; the pipeline marks them in ``meta["landmarks"]``).
    With fewer than ``min_trusted_landmarks`` usable matches, or fewer that agree with the robust fit, it
    returns the chamfer-only fit of ``reference_consecutive`` with a warning and records why; with ``rigid_rescue``
    (the ``robust`` preset) it first fits again from the matches' rigid motion where enough of them share one.
    ``loss: auto`` resolves to chamfer without landmarks and to landmark (mixed when ``w_cd > 0``) with them. The
    pipeline's ``seed`` is used unless the options set ``seed``.
    """

    def __init__(self, options: Optional[dict] = None, *, device: torch.device | str = "cpu", seed: int = 0) -> None:
        self.options = dict(options or {})
        self.device = torch.device(device)
        self.seed = int(seed)
        # validate now, so that a bad option fails before any matcher runs
        if "preset" in self.options:
            self._config(has_correspondences=False)
        else:
            for name in (DEFAULT_CHAMFER_PRESET, DEFAULT_LANDMARK_PRESET, USER_LANDMARK_PRESET):
                NDPConfig.from_options(self._with_seed({**self.options, "preset": name}))

    def _with_seed(self, options: dict) -> dict:
        options.setdefault("seed", self.seed)
        return options

    def _config(self, has_correspondences: bool, user_landmarks_only: bool = False) -> NDPConfig:
        options = dict(self.options)
        options.setdefault("preset", _default_preset(has_correspondences, user_landmarks_only))
        return NDPConfig.from_options(self._with_seed(options))

    def _chamfer_config(self) -> NDPConfig:
        """The chamfer-only fallback: the user's options on the chamfer preset, landmark settings dropped."""
        options = {k: v for k, v in self.options.items() if k != "preset"}
        options["preset"] = DEFAULT_CHAMFER_PRESET
        options["loss"] = "chamfer"
        return NDPConfig.from_options(self._with_seed(options))

    def _select_against_chamfer(self, src: torch.Tensor, tgt: torch.Tensor, src_l: torch.Tensor,
                                tgt_l: torch.Tensor, weights: torch.Tensor, matched, cfg: NDPConfig,
                                chamfer_cfg: NDPConfig):
        """Fit chamfer-only (``chamfer_cfg``) too and keep whichever fit ndp/select.py prefers: (optimiser result,
        diagnostics)."""
        from .select import fit_signals, prefer_chamfer, rule_tests, used_landmarks, void_prefers_chamfer

        chamfer = NDPOptimizer(chamfer_cfg).fit(src, tgt)
        # agreement: the correspondences the matched fit used, within its trust radius
        radius = matched.diagnostics.get("trust_radius")
        used_src, used_tgt, used_weights = used_landmarks(src_l, tgt_l, weights, cfg.use_confidence)
        landmarks = (used_src, used_tgt)
        signals = {name: fit_signals(src, tgt, result.deformation.warp, seed=cfg.seed, landmarks=landmarks,
                                     radius=radius)
                   for name, result in (("matched", matched), ("chamfer", chamfer))}
        ratios = (cfg.select_chamfer_ratio, cfg.select_distortion_ratio, cfg.select_agreement_ratio)
        m, c = signals["matched"], signals["chamfer"]
        use_chamfer = prefer_chamfer(m, c, *ratios)
        tests = rule_tests(m, c, *ratios)
        holdout = None
        if (not use_chamfer and cfg.select_holdout and radius is not None and cfg.select_agreement_ratio is not None
                and tests["chamfer"]):
            # chamfer-only explains the data clearly better, but is more distorted and the matched fit agrees with
            # more of the matches: ask whether it still does on matches it was not fitted to
            holdout = self._holdout_agreement(src, tgt, landmarks, used_weights, chamfer, cfg, radius)
            use_chamfer = holdout["prefers_chamfer"]
            if not use_chamfer and void_prefers_chamfer(holdout, m, c, cfg.min_trusted_landmarks,
                                                        cfg.select_void_distortion_ratio):
                # the matches predict none of each other, and chamfer-only is not clearly more distorted
                holdout["void"] = True
                use_chamfer = True
        reason = None
        if use_chamfer:
            if holdout is not None and holdout.get("void"):
                why = (f"while the correspondences are no evidence either way (held out {holdout['held_out']}: a fit "
                       f"to the others carries {holdout['half_carries']}, chamfer-only {holdout['chamfer_carries']}, "
                       f"both < {cfg.min_trusted_landmarks}) and it is at most {cfg.select_void_distortion_ratio:g} x "
                       f"as distorted ({c['distortion']:.3g} against {m['distortion']:.3g})")
            elif holdout is not None:
                why = (f"and carries as many correspondences the matched fit did not see to within {radius:.3g} m of "
                       f"their targets as a fit to the others does ({holdout['agreement']['chamfer']:.0%} of "
                       f"{holdout['held_out']}, against {holdout['agreement']['half']:.0%})")
            elif tests["distortion"]:
                why = f"without more distortion ({c['distortion']:.3g} against {m['distortion']:.3g})"
            elif c.get("agreement") is not None:
                why = (f"and keeps the matched fit's inliers ({c['agreement']:.0%} of the matches within "
                       f"{radius:.3g} m, against {m['agreement']:.0%})")
            else:
                why = ""
            reason = (f"chamfer: the chamfer-only fit explains the surfaces better (chamfer {c['chamfer']:.4g} "
                      f"against {m['chamfer']:.4g} m) {why}").rstrip()
        selection = {"chosen": "chamfer" if use_chamfer else "matched", "signals": signals, "reason": reason,
                     "chamfer_ratio": cfg.select_chamfer_ratio, "distortion_ratio": cfg.select_distortion_ratio,
                     "agreement_ratio": cfg.select_agreement_ratio, "agreement_radius": radius, "holdout": holdout,
                     "matched_fit": {k: matched.diagnostics.get(k) for k in ("landmarks_given", "landmarks_trusted",
                                                                              "trust_radius", "robust_scale")}}
        if not use_chamfer:
            return matched, selection
        if cfg.select_refit and radius is not None:
            refit, selection["refit"] = self._refit_on_agreement(src, tgt, landmarks, used_weights, chamfer,
                                                                 signals["chamfer"], cfg, radius)
            if refit is not None:
                selection["chosen"] = "refit"
                return refit, selection
        warnings.warn(f"NDP: {reason}; the correspondences are not used", RuntimeWarning, stacklevel=3)
        return chamfer, selection

    def _holdout_agreement(self, src: torch.Tensor, tgt: torch.Tensor, landmarks: tuple, weights: torch.Tensor,
                           chamfer, cfg: NDPConfig, radius: float) -> dict:
        """The agreement test on correspondences a fit did not see (``select_holdout``): fit ``cfg`` to every other
        one of the used correspondences ``landmarks`` (weights ``weights``) and measure the fraction of the rest that
        this fit, and the chamfer-only fit ``chamfer``, carry to within ``radius`` of their targets. Returns the
        diagnostics, with ``prefers_chamfer``: chamfer-only's fraction >= select_agreement_ratio x the fit's, and
        chamfer-only carries at least min_trusted_landmarks of the held-out matches (the evidence the fallback asks
        of a fit to trust it; on a low-overlap validation pair both carried 2 of 53, and chamfer-only was 0.15 m
        worse).

        A fit agrees with the matches it was fitted to by construction, outliers that the robust scale let through
        included; matches that carry information beyond the surfaces also predict matches left out, and wrong ones
        (random, or a consistent error of one region that the rest contradicts) do not."""
        from .select import agreeing

        src_l, tgt_l = landmarks
        num = int(src_l.shape[0])
        need = 2 * max(cfg.min_trusted_landmarks, cfg.min_landmarks)
        info = {"used": num, "required": need, "prefers_chamfer": False, "ratio": cfg.select_agreement_ratio}
        if num < need:
            info["reason"] = f"{num} used correspondences (< {need}): the agreement test on the fitted ones decides"
            return info
        fit_idx = torch.arange(0, num, 2, device=src_l.device)
        check_idx = torch.arange(1, num, 2, device=src_l.device)
        half = NDPOptimizer(cfg).fit(src, tgt, src_l[fit_idx], tgt_l[fit_idx], weights[fit_idx])
        agree = {name: agreeing(warp, src_l[check_idx], tgt_l[check_idx], radius)
                 for name, warp in (("half", half.deformation.warp), ("chamfer", chamfer.deformation.warp))}
        agreement = {name: float(a.to(src_l.dtype).mean()) for name, a in agree.items()}
        carried = int(agree["chamfer"].sum())
        prefers = (agreement["chamfer"] >= cfg.select_agreement_ratio * agreement["half"]
                   and carried >= cfg.min_trusted_landmarks)
        info.update(fitted=int(fit_idx.numel()), held_out=int(check_idx.numel()), agreement=agreement,
                    chamfer_carries=carried, half_carries=int(agree["half"].sum()), prefers_chamfer=bool(prefers),
                    radius=radius,
                    half_fit={k: half.diagnostics.get(k) for k in ("landmarks_given", "landmarks_trusted")})
        info["reason"] = (f"held out {info['held_out']}: a fit to the other {info['fitted']} carries "
                          f"{agreement['half']:.0%} of them to within {radius:.3g} m, chamfer-only "
                          f"{agreement['chamfer']:.0%}")
        return info

    def _refit_on_agreement(self, src: torch.Tensor, tgt: torch.Tensor, landmarks: tuple, weights: torch.Tensor,
                            chamfer, chamfer_signals: dict, cfg: NDPConfig, radius: float):
        """The kept chamfer-only fit, sharpened by the fitted correspondences ``landmarks`` (weights ``weights``) it
        carries to within ``radius``, if they are precise enough to: refit (``cfg``) with every other one of them and
        check the rest. ``chamfer_signals``: the chamfer-only fit's ``fit_signals`` on the same landmarks and radius.
        Returns (the refit's optimiser result, or None to keep chamfer-only; diagnostics).

        Matches that agree with a right chamfer fit only to within their own noise (learned node matches are
        centimetres off) pull it away; exact ones sharpen it. Which it is shows on the held-out half: the refit
        must carry them to their targets clearly better than chamfer-only does, median residual <=
        ``select_refit_ratio`` x chamfer-only's. The refit is also dropped when the rule (ndp/select.py) prefers
        chamfer-only over it."""
        from .select import agreeing, fit_signals, prefer_chamfer

        src_l, tgt_l = landmarks
        ok = torch.nonzero(agreeing(chamfer.deformation.warp, src_l, tgt_l, radius)).flatten()
        need = max(cfg.min_trusted_landmarks, 2 * cfg.min_landmarks)
        info = {"agreeing": int(ok.numel()), "of": int(src_l.shape[0]), "radius": radius, "kept": False}
        if ok.numel() < need:
            info["reason"] = (f"{info['agreeing']} of {info['of']} correspondences agree with the chamfer-only fit "
                              f"(< {need})")
            return None, info
        fit_idx, check_idx = ok[0::2], ok[1::2]
        refit = NDPOptimizer(cfg).fit(src, tgt, src_l[fit_idx], tgt_l[fit_idx], weights[fit_idx])
        with torch.no_grad():
            held = {name: float((result.deformation.warp(src_l[check_idx]).to(tgt_l.dtype) - tgt_l[check_idx])
                                .norm(dim=1).median()) for name, result in (("refit", refit), ("chamfer", chamfer))}
        ratio = held["refit"] / max(held["chamfer"], 1e-12)
        info.update(fitted=int(fit_idx.numel()), held_out=int(check_idx.numel()), held_out_median=held,
                    held_out_ratio=ratio, required_ratio=cfg.select_refit_ratio,
                    landmarks_trusted=refit.diagnostics.get("landmarks_trusted"))
        info["signals"] = fit_signals(src, tgt, refit.deformation.warp, seed=cfg.seed, landmarks=landmarks,
                                      radius=radius)
        info["rule_prefers_chamfer"] = prefer_chamfer(info["signals"], chamfer_signals, cfg.select_chamfer_ratio,
                                                      cfg.select_distortion_ratio, cfg.select_agreement_ratio)
        if ratio > cfg.select_refit_ratio:
            info["reason"] = (f"the refit carries the held-out agreeing matches no closer than chamfer-only does "
                              f"(median {held['refit']:.3g} against {held['chamfer']:.3g} m, ratio {ratio:.2f} > "
                              f"{cfg.select_refit_ratio:g})")
            return None, info
        if info["rule_prefers_chamfer"]:
            info["reason"] = "the rule prefers chamfer-only over the refit too"
            return None, info
        info["kept"] = True
        info["reason"] = (f"refit with {info['fitted']} of the {info['agreeing']} of {info['of']} correspondences the "
                          f"chamfer-only fit carries to within {radius:.3g} m (held-out median residual "
                          f"{held['refit']:.3g} against {held['chamfer']:.3g} m)")
        return refit, info

    def _rigid_rescue(self, src: torch.Tensor, tgt: torch.Tensor, src_l: torch.Tensor, tgt_l: torch.Tensor,
                      weights: torch.Tensor, cfg: NDPConfig, rejected: dict):
        """The fit again from the correspondences' rigid motion (``rigid_rescue``), where the robust fit trusted too
        few of them (its diagnostics ``rejected``). Returns (None, diagnostics) when no rigid motion is shared by
        enough of the used correspondences; otherwise ((rot, trans, moved target, moved target landmarks, optimiser
        result or None), diagnostics), with ``tgt ≈ rot · src + trans`` and the target moved into the source's frame
        by the inverse motion, so that a fit there is followed by the motion. The result is None (diagnostics
        ``kept`` False, ``motion`` True) when the fit from the motion trusts too few landmarks too.
        """
        from nonrigid.ops.ransac import ransac_rigid
        from nonrigid.ops.se3 import rotation_angle

        from .select import used_landmarks

        used_src, used_tgt, _ = used_landmarks(src_l, tgt_l, weights, cfg.use_confidence)
        num = int(used_src.shape[0])
        need = max(cfg.min_trusted_landmarks, 3, math.ceil(cfg.rigid_rescue_min_fraction * num - 1e-9))
        info = {"used": num, "required": need, "thresh": cfg.rigid_rescue_thresh, "motion": False, "kept": False,
                "rejected_fit": {k: rejected.get(k) for k in ("landmarks_given", "landmarks_trusted", "trust_radius",
                                                              "robust_scale")}}
        if num < need:
            info["reason"] = f"{num} used correspondences (< {need})"
            return None, info
        with warnings.catch_warnings():  # a degenerate set is reported below, by its inlier count
            warnings.simplefilter("ignore")
            found = ransac_rigid(used_src, used_tgt, inlier_thresh=cfg.rigid_rescue_thresh, seed=cfg.seed)
        rot, trans = found.rot.to(src.dtype), found.trans.to(src.dtype)
        info.update(inliers=int(found.num_inliers), angle_deg=math.degrees(float(rotation_angle(rot))),
                    shift=float(trans.norm()))
        if found.num_inliers < need:
            info["reason"] = (f"at most {found.num_inliers} of {num} correspondences agree with one rigid motion to "
                              f"within {cfg.rigid_rescue_thresh:g} (< {need})")
            return None, info
        moved_tgt = (tgt - trans) @ rot
        moved_tgt_l = (tgt_l - trans) @ rot
        result = NDPOptimizer(cfg).fit(src, moved_tgt, src_l, moved_tgt_l, weights)
        trusted = result.diagnostics.get("landmarks_trusted")
        info["landmarks_trusted"] = trusted
        info["motion"] = True
        if trusted is not None and trusted < cfg.min_trusted_landmarks:
            info["reason"] = (f"the fit from the rigid motion ({info['inliers']} of {num} within "
                              f"{cfg.rigid_rescue_thresh:g}; {info['angle_deg']:.1f} deg, shift {info['shift']:.3g}) "
                              f"trusts only {trusted} landmarks too: chamfer-only from that motion")
            return (rot, trans, moved_tgt, moved_tgt_l, None), info
        info["kept"] = True
        info["reason"] = (f"fitted from the correspondences' rigid motion ({info['inliers']} of {num} within "
                          f"{cfg.rigid_rescue_thresh:g}; {info['angle_deg']:.1f} deg, shift {info['shift']:.3g}): "
                          f"{trusted} landmarks trusted, against {rejected.get('landmarks_trusted')} from the "
                          f"identity")
        return (rot, trans, moved_tgt, moved_tgt_l, result), info

    def _rescue_where_few_trusted(self, src: torch.Tensor, tgt: torch.Tensor, src_l: torch.Tensor,
                                  tgt_l: torch.Tensor, weights: torch.Tensor, cfg: NDPConfig, rejected: dict):
        """``rigid_rescue_trust_fraction``: the rescue where the fit from the identity (its diagnostics ``rejected``)
        trusts enough landmarks for no fallback but few of those given. Returns (what :meth:`_rigid_rescue` returns,
        with a refit, diagnostics) where that refit trusts more landmarks than ``rejected``, else (None,
        diagnostics with ``kept`` False): the fit from the identity stays."""
        trusted, given = rejected.get("landmarks_trusted"), rejected.get("landmarks_given")
        rescued, info = self._rigid_rescue(src, tgt, src_l, tgt_l, weights, cfg, rejected)
        info["trigger"] = (f"{trusted} of {given} landmarks trusted (< rigid_rescue_trust_fraction="
                           f"{cfg.rigid_rescue_trust_fraction:g})")
        refit = rescued[4] if rescued is not None else None
        refit_trusted = None if refit is None else refit.diagnostics.get("landmarks_trusted")
        if refit_trusted is not None and refit_trusted > trusted:
            return rescued, info
        info["kept"] = False
        against = f", against {refit_trusted} from the motion" if refit_trusted is not None else ""
        info["reason"] = (f"{info.get('reason')}; the fit from the identity is kept ({trusted} landmarks "
                          f"trusted{against})")
        return None, info

    def _against_identity(self, src: torch.Tensor, tgt: torch.Tensor, src_l: torch.Tensor, tgt_l: torch.Tensor,
                          weights: torch.Tensor, rescued: Deformation, cfg: NDPConfig):
        """The guard of ``rigid_rescue``: chamfer-only NDP from the identity (what the fallback gives without the
        rescue) against the rescued deformation ``rescued``, both on the pair as given, by the rule of
        ndp/select.py with ``cfg``'s ratios (agreement within rigid_rescue_thresh). Returns (chamfer-only's
        optimiser result, diagnostics with ``prefers_identity``): a wrong shared motion then cannot leave the
        registration worse than the fallback it replaced, by the same test that guards every matched fit."""
        from .select import fit_signals, prefer_chamfer, used_landmarks

        plain = NDPOptimizer(self._chamfer_config()).fit(src, tgt)
        used_src, used_tgt, _ = used_landmarks(src_l, tgt_l, weights, cfg.use_confidence)
        signals = {name: fit_signals(src, tgt, warp, seed=cfg.seed, landmarks=(used_src, used_tgt),
                                     radius=cfg.rigid_rescue_thresh)
                   for name, warp in (("rescued", rescued.warp), ("identity", plain.deformation.warp))}
        prefers = prefer_chamfer(signals["rescued"], signals["identity"], cfg.select_chamfer_ratio,
                                 cfg.select_distortion_ratio, cfg.select_agreement_ratio)
        return plain, {"signals": signals, "prefers_identity": bool(prefers)}

    def fit(self, pair: PointCloudPair, correspondences: Optional[Correspondences] = None) -> Deformation:
        """Fit the pyramid; ``deformation.diagnostics`` holds levels, iterations, losses, landmarks, fallback, seconds.
        The deformation is the pyramid itself, or (``rigid_rescue``) a :class:`nonrigid.normalize.FramedDeformation`
        of the pyramid fitted after the correspondences' rigid motion."""
        t0 = time.perf_counter()
        user_only = _only_user_landmarks(correspondences)
        cfg = self._config(correspondences is not None, user_only)
        src = pair.src.to(self.device)
        if not src.is_floating_point():
            src = src.float()
        tgt = pair.tgt.to(device=self.device, dtype=src.dtype)
        src_l = tgt_l = weights = None
        if correspondences is not None:
            src_l = correspondences.src_points.to(device=self.device, dtype=src.dtype)
            tgt_l = correspondences.tgt_points.to(device=self.device, dtype=src.dtype)
            weights = correspondences.confidence.to(device=self.device, dtype=src.dtype)
        preset = self.options.get("preset", _default_preset(correspondences is not None, user_only))
        fallback = None
        if src_l is not None and cfg.min_trusted_landmarks > 0:
            usable = int((weights > 0).sum()) if cfg.use_confidence else int(src_l.shape[0])
            if usable < cfg.min_trusted_landmarks:
                fallback = (f"chamfer: {usable} usable correspondence(s) < min_trusted_landmarks="
                            f"{cfg.min_trusted_landmarks}")
        result = None
        rescue = motion = None
        landmark_cfg, tgt_given, tgt_l_given = cfg, tgt, tgt_l
        if fallback is None:
            result = NDPOptimizer(cfg).fit(src, tgt, src_l, tgt_l, weights)
            trusted = result.diagnostics.get("landmarks_trusted")
            if trusted is not None and trusted < cfg.min_trusted_landmarks:
                fallback = (f"chamfer: only {trusted} of {result.diagnostics['landmarks_given']} landmarks agree "
                            f"with the robust fit (residual < {result.diagnostics['trust_radius']:.4g} m; "
                            f"min_trusted_landmarks={cfg.min_trusted_landmarks})")
                if cfg.rigid_rescue and not user_only:
                    rescued, rescue = self._rigid_rescue(src, tgt, src_l, tgt_l, weights, cfg, result.diagnostics)
                    if rescued is not None:
                        # from here on the fit, the choice against chamfer-only and the fallback are made in the
                        # frame of the matches' rigid motion; the deformation returned is that fit followed by the
                        # motion, unless chamfer-only from the identity beats it (below)
                        rot, trans, tgt, tgt_l, refit = rescued
                        motion = (rot, trans)
                        if refit is not None:
                            result, fallback = refit, None
            elif (cfg.rigid_rescue and not user_only and trusted is not None
                  and trusted < cfg.rigid_rescue_trust_fraction * (result.diagnostics.get("landmarks_given") or 0)):
                # enough trusted landmarks for no fallback, but few of the many given: the matches' rigid motion too
                rescued, rescue = self._rescue_where_few_trusted(src, tgt, src_l, tgt_l, weights, cfg,
                                                                 result.diagnostics)
                if rescued is not None:
                    rot, trans, tgt, tgt_l, result = rescued
                    motion = (rot, trans)
        selection = None
        if fallback is None and src_l is not None and cfg.select_against_chamfer and not user_only:
            chamfer_cfg = self._chamfer_config()
            result, selection = self._select_against_chamfer(src, tgt, src_l, tgt_l, weights, result, cfg,
                                                             chamfer_cfg)
            if selection["chosen"] == "chamfer":  # the report names the config the kept fit was made with
                cfg, preset = chamfer_cfg, DEFAULT_CHAMFER_PRESET
        rejected = None
        if fallback is not None:
            # Too few trustworthy matches: the result chamfer-only NDP gives (--matcher none), so that a bad
            # set of correspondences can never make the registration worse than ignoring it.
            rejected = None if result is None else result.diagnostics
            cfg = self._chamfer_config()
            preset = DEFAULT_CHAMFER_PRESET
            result = NDPOptimizer(cfg).fit(src, tgt)
            if motion is None:
                warnings.warn(f"NDP: {fallback}; fitted without correspondences", RuntimeWarning, stacklevel=2)
        deformation = result.deformation
        if motion is not None:
            from nonrigid.normalize import FramedDeformation

            deformation = FramedDeformation(deformation, 1.0, *motion)
            plain, rescue["against_identity"] = self._against_identity(src, tgt_given, src_l, tgt_l_given, weights,
                                                                       deformation, landmark_cfg)
            if rescue["against_identity"]["prefers_identity"]:
                # the rescued fit explains the surfaces clearly worse than chamfer-only from where the pair came
                fallback = (f"chamfer: {rescue.get('reason')}; chamfer-only from the identity explains the surfaces "
                            f"better (chamfer {rescue['against_identity']['signals']['identity']['chamfer']:.4g} "
                            f"against {rescue['against_identity']['signals']['rescued']['chamfer']:.4g} m)")
                rescue["selection"], selection, motion = selection, None, None
                cfg, preset, result, deformation = self._chamfer_config(), DEFAULT_CHAMFER_PRESET, plain, \
                    plain.deformation
            elif fallback is not None:
                fallback = f"chamfer from the correspondences' rigid motion: {rescue['reason']}"
            if fallback is not None:
                warnings.warn(f"NDP: {fallback}", RuntimeWarning, stacklevel=2)
        synchronize(self.device)
        if result.diagnostics.get("non_finite_levels"):
            # the optimiser keeps the last finite parameters; the pipeline stops the pair instead of
            # returning a deformation whose fit silently ended early
            raise NumericalError("deform", f"NDP loss became non-finite at pyramid level(s) "
                                           f"{result.diagnostics['non_finite_levels']}")
        diagnostics = dict(result.diagnostics)
        if rescue is not None:
            diagnostics["rigid_rescue"] = rescue
        if selection is not None:
            diagnostics["selection"] = selection
            if selection["chosen"] == "chamfer":
                diagnostics["fallback"] = selection["reason"]
            elif selection["chosen"] == "refit":
                diagnostics["refit"] = selection["refit"]["reason"]
        if fallback is not None:
            diagnostics["fallback"] = fallback
            if rejected is not None:
                diagnostics["rejected_fit"] = {k: rejected.get(k) for k in ("landmarks_given", "landmarks_trusted",
                                                                            "trust_radius", "robust_scale")}
        diagnostics.update(
            backend="ndp",
            preset=preset,
            config=cfg.to_dict(),
            converged=result.converged,
            seconds=time.perf_counter() - t0,
        )
        deformation.diagnostics = diagnostics
        return deformation
