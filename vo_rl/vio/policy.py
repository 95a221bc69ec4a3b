"""What chooses the frontend's parameters inside the VIO loop: fixed parameters, or an RL run.

Both expose the same small interface, driven by :func:`vo_rl.vio.run.run_once` once per image:
``reset()`` before a run, ``params(gray)`` before the image's frontend update (the parameters to
use), ``updated(result)`` after it.

:class:`PolicyInLoop` runs a `vo-rl train` run directory (``model.zip``, ``env.json``,
``encoder/``) as the paper does on real data: one action shared across ``updates_per_step`` = 4
frontend updates. At a decision (the first image of each group of four) the observation is built
by :class:`vo_rl.rl.env.ObservationBuilder`, the object :class:`vo_rl.rl.env.FrontendEnv` builds
its observations with, from

* the frozen encoder's embedding of that image (the run's ``encoder/``, the grey image as the
  store holds it, at the camera's native resolution: the encoder ends in global pooling, so it
  takes any size, and the three parameters act on native pixels, so the embedding should describe
  the texture at the pixel scale the frontend sees; resizing to the training frames' size would
  change that scale and the aspect ratio),
* the tracked-feature counts after the final update of the previous two decision steps, divided
  by the *training* env's ``frontend.num_pts`` (``env.json``; the same normalisation as in
  training),
* the previous step's parameters as their bin-centre action, and the new-sequence / first-step
  flags (1 on the first image the frontend processes in a run, 0 after),
* for a run trained with ``frontend_state``, the final update's budget load (the training run's
  ``s`` and budget, over the K updates of a step here), detected share and KLT / RANSAC losses.

The deterministic actor (:class:`vo_rl.rl.policy.DeterministicActor`) maps it to an action,
:func:`vo_rl.scoring.params.params_from_action` to ``FrontendParams``. Each decision's cost
(embedding + actor) is timed separately from the frontend's.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from vo_data.config import load_config
from vo_data.errors import UserError

#: The paper's protocol on real sequences: one action for four frontend updates.
UPDATES_PER_STEP = 4


class FixedParams:
    """The same ``FrontendParams`` on every image (static presets, PSO)."""

    kind = "static"

    def __init__(self, params: Any) -> None:
        self.fixed = params
        self.decision_s: list[float] = []

    def reset(self) -> None:
        self.decision_s = []

    def warm_up(self, gray: np.ndarray) -> None:
        pass

    def params(self, gray: np.ndarray) -> Any:
        return self.fixed

    def updated(self, result: Any) -> None:
        pass

    def describe(self) -> dict:
        p = self.fixed
        return {"fast_threshold": p.fast_threshold, "patch_size": p.patch_size, "ransac_px": p.ransac_px}


class PolicyInLoop:
    """An RL run's deterministic actor choosing the parameters every ``updates_per_step`` images.

    Args:
        run_dir: a ``vo-rl train`` run directory.
        updates_per_step: frontend updates per decision (4, the paper's protocol on real data).

    Raises:
        UserError: not a run directory, or its observation layout is not this version's.
    """

    kind = "rl"

    def __init__(self, run_dir: str | Path, updates_per_step: int = UPDATES_PER_STEP) -> None:
        import torch

        from vo_rl.rl import env as venv
        from vo_rl.rl.rollout import PolicyController

        if updates_per_step < 1:
            raise UserError(f"--updates-per-step {updates_per_step}: expected at least 1")
        run = Path(run_dir)
        if not (run / "env.json").is_file():
            raise UserError(f"--policy {run_dir}: no env.json; expected a run directory written by `vo-rl train`")
        torch.set_num_threads(1)  # one core for the policy, as in evaluation
        self.controller = PolicyController(run)  # refuses an observation layout it cannot build
        env_json = self.controller.env_json
        env = load_config(venv.EnvConfig, env_json.get("env") or {}, str(run / "env.json"))
        self.num_pts = env.frontend.num_pts
        # the budget load of the frontend state is relative to one decision step of K updates here
        self.observation = venv.ObservationBuilder(self.num_pts, env.reward, env.runtime_model,
                                                   updates_per_step)
        self.updates_per_step = int(updates_per_step)
        self.run_dir = str(run)
        self.train_sizes = sorted({(int(r["width"]), int(r["height"])) for r in
                                   json.loads((run / "split.json").read_text())}) if (run / "split.json").is_file() else []
        self.reset()

    def reset(self) -> None:
        """A new run: no previous decision (the env's state after a reset)."""
        self.observation.reset()
        self._k = 0
        self._new_sequence = True
        self._params = None
        self.decision_s: list[float] = []
        self.observations: list[np.ndarray] = []

    def warm_up(self, gray: np.ndarray) -> None:
        """One untimed embedding + actor call (torch's first call in a process is slower)."""
        self.controller({"obs": self.observation.build(self.controller.embed(gray), True)})

    def params(self, gray: np.ndarray) -> Any:
        if self._k == 0:
            t = time.perf_counter()
            # what the actor reads: the run's own layout (the paper's 135 entries, or 139)
            obs = self.observation.build(self.controller.embed(gray), self._new_sequence)[:self.controller.obs_dim]
            self._params = self.controller({"obs": obs})
            self.decision_s.append(time.perf_counter() - t)
            self.observations.append(obs)
        return self._params

    def updated(self, result: Any) -> None:
        self._k += 1
        if self._k == self.updates_per_step:
            self.observation.end_step(result, self._params)
            self._k = 0
            self._new_sequence = False

    def describe(self) -> dict:
        return {"run_dir": self.run_dir, "updates_per_step": self.updates_per_step,
                "encoder_id": self.controller.encoder_id, "count_normaliser_num_pts": self.num_pts,
                "encoder_input": "native camera resolution (no resize)",
                "training_frame_sizes": [list(s) for s in self.train_sizes]}
