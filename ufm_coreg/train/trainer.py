"""The trainer: one stage (or a fine-tuning run) of UFM training with exact resume.

``Trainer(cfg)`` builds the model (fresh from a preset, from ``model.init`` weights, or from the
resume checkpoint when one exists), applies the stage's freeze schedule (:mod:`freeze`), AdamW
(β = 0.9/0.98, the paper's lr 1e-4 by default) with linear warm-up + cosine decay, the data
(:mod:`data`: a batch is a function of (seed, step)) and the validator. ``fit()`` runs until
``run.max_steps`` or ``run.max_minutes`` (wall time summed over resumed runs), checkpoints every K
steps or minutes to ONE file (atomic overwrite), validates every ``validation.every_steps``, writes a
JSONL log and, at the end, exports the weights with :func:`ufm_coreg.model.save_weights`.

Exact resume: the checkpoint restores model, optimiser, scheduler, RNG states and the step; since
batches and the fine-match subsampling are seeded by (seed, step), a run killed and resumed produces
the same loss curve as an uninterrupted one (``tests/train/test_resume.py``).
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import ConfigError
from ..modalities import pair_key
from .checkpoint import capture_rng, load_resume, restore_rng, save_resume
from .config import TrainConfig
from .data import TrainData, collate, step_rng
from .freeze import apply_schedule, set_train_mode
from .losses import coarse_loss, fine_loss_epipolar, fine_loss_exact

log = logging.getLogger(__name__)

__all__ = ["Trainer", "resolve_device", "lr_lambda"]


def resolve_device(name: str = "auto") -> str:
    import torch

    name = str(name or "auto").lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda asked for but no CUDA GPU is available; use --device cpu or auto")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise ConfigError(f"unknown device {name!r}; use auto, cpu or cuda")
    return name


def lr_lambda(optim_cfg, horizon: Callable[[], int | None] | None = None) -> Callable[[int], float]:
    """Multiplier of the base lr at a step: linear warm-up, then cosine to ``min_lr_ratio`` at the
    horizon (``optim.total_steps``, or ``horizon()`` for "auto"; constant while it is unknown)."""
    warm = max(int(optim_cfg.warmup_steps), 0)
    lo = float(optim_cfg.min_lr_ratio)
    cosine = optim_cfg.schedule == "cosine"
    fixed = None if optim_cfg.total_steps == "auto" else int(optim_cfg.total_steps)

    def f(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        total = fixed if fixed is not None else (horizon() if horizon is not None else None)
        if not cosine or total is None:
            return 1.0
        total = max(int(total), warm + 1)
        t = min(1.0, (step - warm) / max(total - warm, 1))
        return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * t))

    return f


def _apply_h(H, pts):
    """Torch: 3×3 homographies [M,3,3] on points [M,2] (float64 inside)."""
    import torch

    p = torch.cat([pts.to(torch.float64), torch.ones_like(pts[:, :1], dtype=torch.float64)], dim=1)
    q = torch.einsum("mij,mj->mi", H.to(torch.float64), p)
    return (q[:, :2] / q[:, 2:3]).to(pts.dtype)


class Trainer:
    """See the module docstring. ``resume=False`` ignores an existing checkpoint (it is overwritten)."""

    def __init__(self, cfg: TrainConfig, device: str | None = None, resume: bool = True,
                 data_root: str | Path | None = None):
        import torch

        self.cfg = cfg
        run = cfg.run
        self.device = resolve_device(device or run.device)
        if self.device == "cpu":
            torch.set_num_threads(max(1, int(run.threads)))
        self.out = Path(run.out)
        self.resume_path = Path(run.resume) if run.resume else self.out / "resume.pt"
        self.export_path = Path(run.export) if run.export else self.out / "weights.pt"
        self.log_path = self.out / "log.jsonl"
        self.data = TrainData.from_config(cfg, Path(data_root) if data_root else None)
        self.data_root = data_root
        self.step = 0
        self.elapsed = 0.0
        self.last_val: dict | None = None
        self.last_val_step: int | None = None
        self._validator = None
        #: early stopping (validation.keep_best): {"metric", "value", "step", "sha256"} of the best export
        self.best: dict | None = None
        # seed before the model is built: its initialisation draws from torch's global generator
        import random

        torch.manual_seed(int(run.seed))
        np.random.seed(int(run.seed) % 2**32)
        random.seed(int(run.seed))
        state = None
        if resume and self.resume_path.exists():
            state = load_resume(self.resume_path)
            old_stage = json.loads(state.get("train_config") or "{}").get("schedule", {}).get("name")
            if old_stage and old_stage != cfg.schedule.name:
                raise ConfigError(f"resume checkpoint {self.resume_path} belongs to {old_stage}, not "
                                  f"{cfg.schedule.name}; give this stage its own run.resume or use --no-resume")
            log.info("resuming from %s at step %d", self.resume_path, int(state["step"]))
        self.model = self._build_model(state)
        self.model.to(self.device)
        self.schedule_modalities, self.schedule_pairs = self._schedule_targets()
        self.params = apply_schedule(self.model, cfg.schedule.name, self.schedule_modalities,
                                     self.schedule_pairs, cfg.schedule.extra, cfg.schedule.frozen)
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(self.params, lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)
        #: cosine horizon for total_steps "auto" (None until known; see _maybe_fix_horizon)
        self.horizon: int | None = run.max_steps if o.total_steps == "auto" and run.max_steps else None
        self._step_times: list[float] = []
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(o, lambda: self.horizon))
        if state is not None:
            self._restore(state)

    # ------------------------------------------------------------------------------ building
    def _build_model(self, state):
        from ..model import UFM, UFMConfig, load_weights

        mc = self.cfg.model
        if state is not None:
            model = UFM(UFMConfig.from_dict(state["model_config"]))
            model.load_state_dict(state["model"], strict=True)
            return model
        if mc.init:
            model = load_weights(mc.init)
            if mc.overrides:
                def norm(v):
                    return tuple(v) if isinstance(v, (list, tuple)) else v

                fields = {k: v for k, v in mc.overrides.items() if norm(getattr(model.cfg, k, None)) != norm(v)}
                if fields:
                    # numbers that do not change the architecture may still be overridden
                    safe = {"match_threshold", "border_rm", "coarse_temperature"}
                    bad = sorted(set(fields) - safe)
                    if bad:
                        raise ConfigError(f"model.overrides {bad} conflict with the architecture of {mc.init}; "
                                          "drop them (the init weights fix the architecture)")
                    model.cfg = model.cfg.replace(**fields)
        else:
            model = UFM(UFMConfig.preset(mc.preset, **dict(mc.overrides)))
        for m in sorted(self.data.modalities - set(model.cfg.modalities)):
            log.info("adding modality %s to the model (assistants start from the generic network)", m)
            model.add_modality(m)
        missing = sorted({pair_key(a, b) for a, b in self.data.pairs} - set(model.cfg.pairs))
        if missing:
            raise ConfigError(f"the model has no pair assistants for {missing}; add them to model.overrides.pairs")
        return model

    def _schedule_targets(self) -> tuple[list[str], list[str]]:
        s = self.cfg.schedule
        mods = list(s.modalities) or sorted(self.data.modalities)
        pairs = [pair_key(*p.split("-")) if isinstance(p, str) else pair_key(*p) for p in s.pairs]
        if not pairs:
            pairs = sorted({pair_key(a, b) for a, b in self.data.pairs})
        if s.name == "stage3" and not s.modalities:
            mods = sorted({m for p in pairs for m in p.split("-")})
        return mods, pairs

    # ------------------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {
            "format": "ufm-coreg-resume-1",
            "step": self.step,
            "elapsed": self.elapsed,
            "model_config": self.model.cfg.to_dict(),
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": capture_rng(),
            "train_config": json.dumps(self.cfg.to_dict()),
            "last_val": json.dumps(self.last_val),
            "last_val_step": self.last_val_step,
            "horizon": -1 if self.horizon is None else int(self.horizon),
            "best": json.dumps(self.best),
        }

    def _restore(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        restore_rng(state["rng"])
        self.step = int(state["step"])
        self.elapsed = float(state["elapsed"])
        self.last_val = json.loads(state.get("last_val") or "null")
        self.last_val_step = state.get("last_val_step")
        self.best = json.loads(state.get("best") or "null")
        h = int(state.get("horizon", -1))
        if h > 0:
            self.horizon = h
        old = json.loads(state.get("train_config") or "{}")
        for sec in ("data", "augment", "loss", "optim", "schedule"):
            if old.get(sec) != self.cfg.to_dict().get(sec):
                log.warning("the %s section differs from the one the checkpoint was made with; the resumed run "
                            "will not reproduce an uninterrupted one", sec)
        self._truncate_log()

    def save_checkpoint(self) -> float:
        return save_resume(self.resume_path, self.state_dict())

    def _truncate_log(self) -> None:
        if not self.log_path.exists():
            return
        keep = []
        for line in self.log_path.read_text().splitlines():
            try:
                if int(json.loads(line).get("step", 0)) <= self.step:
                    keep.append(line)
            except ValueError:
                continue
        self.log_path.write_text("".join(x + "\n" for x in keep))

    def _log(self, rec: dict) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    # ------------------------------------------------------------------------------ one step
    def compute_losses(self, batch: dict, step: int) -> tuple:
        """Forward pass and losses of one collated batch; returns (total, stats dict)."""
        import torch

        model, lc_cfg = self.model, self.cfg.loss
        feats = model.extract(batch["image0"], batch["image1"], batch["modalities"], batch["mask0"], batch["mask1"])
        H = batch["H"]
        exact = ~torch.isnan(H[:, 0, 0])
        zero = feats["feat_c0"].sum() * 0.0
        stats: dict = {}
        loss_c = zero
        conf = None
        if bool(exact.any()):
            conf = model.coarse_confidence(feats)
            e = exact
            loss_c, st = coarse_loss(conf[e], batch["gt_j"][e], batch["cells0"][e], batch["cells1"][e], lc_cfg)
            stats.update(st)
        # fine: refine GT coarse matches (exact geometry), at most max_fine_per_pair per pair
        gt_j = batch["gt_j"].cpu().numpy()
        rng = step_rng(self.cfg.run.seed, step, 1)
        bs, ii = [], []
        for b in np.nonzero(exact.cpu().numpy())[0]:
            rows = np.nonzero(gt_j[b] >= 0)[0]
            if len(rows) > lc_cfg.max_fine_per_pair:
                rows = np.sort(rng.choice(rows, lc_cfg.max_fine_per_pair, replace=False))
            bs.append(np.full(len(rows), b))
            ii.append(rows)
        loss_f = zero
        if bs and sum(len(x) for x in bs):
            b_ids = torch.from_numpy(np.concatenate(bs)).long().to(self.device)
            i_ids = torch.from_numpy(np.concatenate(ii)).long().to(self.device)
            j_ids = batch["gt_j"][b_ids, i_ids]
            fine = model.fine_predict(feats, b_ids, i_ids, j_ids)
            target = _apply_h(H[b_ids], fine["kpts0"].detach())
            loss_f = fine_loss_exact(fine["kpts1"], target, fine["sigma2"], lc_cfg)
            with torch.no_grad():
                stats["fine_err_px"] = float(torch.linalg.norm(fine["kpts1"] - target, dim=1).mean())
                stats["n_fine"] = int(len(b_ids))
        if batch["F"] is not None and bool((~exact).any()):
            loss_f = loss_f + self._fine_relative(feats, batch, ~exact, conf)
        total = lc_cfg.alpha * loss_c + lc_cfg.beta * loss_f
        stats.update(loss=float(total.detach()), loss_c=float(loss_c.detach()), loss_f=float(loss_f.detach()))
        return total, stats

    def _fine_relative(self, feats, batch, rel, conf):
        """Epipolar + λ·cycle fine loss for pairs with a fundamental matrix only (no H).

        Coarse pairs come from the network itself (mutual nearest neighbours of the dual softmax,
        no gradient). Forward ĵ = h_{1→2}(i); backward: the images are swapped and the cell k that
        holds ĵ is refined back into image0; h_{2→1}(ĵ) ≈ h_{2→1}(centre_k) + (ĵ − centre_k), a
        first-order (locally translational) correction since queries sit at cell centres.
        """
        import torch

        model = self.model
        if conf is None:
            conf = model.coarse_confidence(feats)
        with torch.no_grad():
            c = conf.detach()
            mx = (c == c.max(dim=2, keepdim=True).values) & (c == c.max(dim=1, keepdim=True).values) & (c > 0)
            mx &= rel[:, None, None]
            b_ids, i_ids, j_ids = torch.nonzero(mx, as_tuple=True)
        if len(b_ids) == 0:
            return conf.sum() * 0.0
        fwd = model.fine_predict(feats, b_ids, i_ids, j_ids)
        F = batch["F"][b_ids]
        idx = torch.nonzero(rel).flatten()
        sub = {k: batch[k][idx] for k in ("image0", "image1")}
        mods = [tuple(reversed(batch["modalities"][int(k)])) for k in idx]
        m0 = None if batch["mask0"] is None else batch["mask0"][idx]
        m1 = None if batch["mask1"] is None else batch["mask1"][idx]
        rev = model.extract(sub["image1"], sub["image0"], mods, m1, m0)
        remap = torch.full((len(rel),), -1, dtype=torch.long, device=idx.device)
        remap[idx] = torch.arange(len(idx), device=idx.device)
        hc, wc = feats["hw1_c"]
        jh = fwd["kpts1"].detach()
        col = torch.clamp(torch.floor((jh[:, 0] + 0.5) / 8), 0, wc - 1).long()
        row = torch.clamp(torch.floor((jh[:, 1] + 0.5) / 8), 0, hc - 1).long()
        k_ids = row * wc + col
        back = model.fine_predict(rev, remap[b_ids], k_ids, i_ids)
        centre_k = torch.stack([8.0 * col + 3.5, 8.0 * row + 3.5], dim=1).to(jh.dtype)
        back0 = back["kpts1"] + (fwd["kpts1"] - centre_k)
        return fine_loss_epipolar(fwd["kpts0"], fwd["kpts1"], F, fwd["sigma2"], back0, self.cfg.loss)

    def train_step(self) -> dict:
        """One optimiser step on the batch of the current step; returns its stats."""
        import torch

        t0 = time.time()
        set_train_mode(self.model)
        pairs = self.data.batch(self.step)
        batch = collate(pairs, self.device)
        t_data = time.time() - t0
        self.optimizer.zero_grad(set_to_none=True)
        total, stats = self.compute_losses(batch, self.step)
        if total.requires_grad:
            total.backward()
            if self.cfg.optim.grad_clip > 0:
                gn = torch.nn.utils.clip_grad_norm_(self.params, self.cfg.optim.grad_clip)
                stats["grad_norm"] = float(gn)
            self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        dt = time.time() - t0
        stats.update(step=self.step, lr=float(self.optimizer.param_groups[0]["lr"]), seconds=round(dt, 3),
                     data_seconds=round(t_data, 3), pairs_per_s=round(len(pairs) / max(dt, 1e-9), 3),
                     modalities="-".join(pairs[0].modalities))
        return stats

    # ------------------------------------------------------------------------------ validation / export
    @property
    def validator(self):
        if self._validator is None:
            from .validation import Validator

            self._validator = Validator.from_config(self.cfg.validation, self.data_root)
            log.info("validation: %d pairs", len(self._validator.pairs))
        return self._validator

    def validate(self) -> dict:
        import torch

        rng = torch.get_rng_state()
        res = self.validator.run(self.model, self.device)
        torch.set_rng_state(rng)
        self.last_val, self.last_val_step = res, self.step
        return res

    def _consider_best(self, res: dict) -> dict | None:
        """validation.keep_best: export now when ``res`` beats the best validation so far; returns the
        new best record (None when it did not improve or keep_best is off)."""
        metric = self.cfg.validation.keep_best
        if not metric:
            return None
        if metric not in res:
            raise ConfigError(f"validation.keep_best {metric!r} is not a validation metric; use one of "
                              f"{', '.join(sorted(k for k in res if isinstance(res[k], (int, float))))}")
        value = float(res[metric])
        if self.best is not None and value <= float(self.best["value"]):
            return None
        _, sha = self.export()
        self.best = {"metric": metric, "value": value, "step": self.step, "sha256": sha}
        return self.best

    def _maybe_fix_horizon(self) -> None:
        """For total_steps "auto" with a time budget: once warm-up is over, horizon = the step reached
        when the remaining minutes are spent at the median step time measured so far (fixed once)."""
        o, r = self.cfg.optim, self.cfg.run
        if o.total_steps != "auto" or self.horizon is not None or not r.max_minutes:
            return
        if self.step < max(int(o.warmup_steps), 20) or len(self._step_times) < 10:
            return
        per = float(np.median(self._step_times))
        remaining = max(60.0 * r.max_minutes - self.elapsed, 0.0)
        self.horizon = int(self.step + remaining / max(per, 1e-3))
        log.info("cosine horizon fixed at step %d (%.2f s/step, %.1f min left)", self.horizon, per, remaining / 60)

    def export(self, path: str | Path | None = None) -> tuple[Path, str]:
        """Write the weights file (save_weights format); returns (path, SHA-256)."""
        from ..model import save_weights

        path = Path(path) if path else self.export_path
        meta = {
            "stage": self.cfg.schedule.name, "steps": self.step, "train_minutes": round(self.elapsed / 60.0, 2),
            "trained_modalities": self.schedule_modalities, "trained_pairs": self.schedule_pairs,
            "sources": [s.name for s in self.data.sources], "validation": self.last_val,
            "config": self.cfg.to_dict(), "init": self.cfg.model.init,
        }
        sha = save_weights(path, self.model, meta)
        return path, sha

    # ------------------------------------------------------------------------------ loop
    def _budget_reason(self) -> str | None:
        r = self.cfg.run
        if r.max_steps is not None and self.step >= r.max_steps:
            return "max_steps"
        if r.max_minutes is not None and self.elapsed >= 60.0 * r.max_minutes:
            return "max_minutes"
        return None

    def fit(self, callback: Callable[[dict], None] | None = None,
            should_stop: Callable[[], bool] | None = None, export: bool = True) -> dict:
        """Train until the budget is spent; returns a summary (reason, step, minutes, validation,
        export path and SHA-256). ``callback`` gets every stats / validation record; ``should_stop``
        is polled between steps (True: checkpoint and return without exporting). Ctrl-C checkpoints
        and re-raises."""
        r, v = self.cfg.run, self.cfg.validation
        t_start, base = time.time(), self.elapsed
        last_ckpt_t, last_ckpt_step = time.time(), self.step

        def emit(rec):
            self._log(rec)
            if callback is not None:
                callback(rec)

        def validated(res):
            emit({"event": "val", "step": self.step, **res})
            best = self._consider_best(res)
            if best is not None:
                emit({"event": "best", "path": str(self.export_path), **best})

        if v.at_start and self.step == 0 and self._budget_reason() is None:
            validated(self.validate())
        reason = None
        try:
            while True:
                reason = self._budget_reason()
                if reason is not None:
                    break
                if should_stop is not None and should_stop():
                    reason = "stopped"
                    break
                t_step = time.time()
                stats = self.train_step()
                self.elapsed = base + (time.time() - t_start)
                self._step_times.append(time.time() - t_step)
                self._maybe_fix_horizon()
                stats["elapsed_min"] = round(self.elapsed / 60.0, 3)
                if self.step % max(1, r.log_every) == 0 or self.step == 1:
                    self._log({"event": "train", **stats})
                if callback is not None:
                    callback({"event": "train", **stats})
                if v.every_steps and self.step % v.every_steps == 0:
                    res = self.validate()
                    self.elapsed = base + (time.time() - t_start)
                    validated(res)
                due = (r.checkpoint_every_steps and self.step - last_ckpt_step >= r.checkpoint_every_steps) or \
                      (r.checkpoint_every_minutes and time.time() - last_ckpt_t >= 60.0 * r.checkpoint_every_minutes)
                if due:
                    mb = self.save_checkpoint()
                    last_ckpt_t, last_ckpt_step = time.time(), self.step
                    emit({"event": "checkpoint", "step": self.step, "path": str(self.resume_path), "mb": round(mb, 2)})
        except KeyboardInterrupt:
            self.elapsed = base + (time.time() - t_start)
            self.save_checkpoint()
            emit({"event": "checkpoint", "step": self.step, "path": str(self.resume_path), "interrupted": True})
            raise
        summary: dict = {"reason": reason, "step": self.step, "minutes": round(self.elapsed / 60.0, 2),
                         "resume": str(self.resume_path)}
        if reason != "stopped" and export:
            if self.last_val is None or self.last_val_step != self.step:
                validated(self.validate())
            if v.keep_best and self.best is not None:
                # the export already holds the best validation's weights (written when it was measured)
                path, sha = self.export_path, self.best["sha256"]
                summary.update(export=str(path), sha256=sha, best=dict(self.best))
                emit({"event": "export", "step": int(self.best["step"]), "path": str(path), "sha256": sha,
                      "kept_best": True})
            else:
                path, sha = self.export()
                summary.update(export=str(path), sha256=sha)
                emit({"event": "export", "step": self.step, "path": str(path), "sha256": sha})
        summary["validation"] = self.last_val
        self.save_checkpoint()
        emit({"event": "done", **{k: summary[k] for k in ("reason", "step", "minutes")}})
        return summary
