"""What drives the ego of a closed-loop episode: the `Policy` protocol every driver implements.

A closed-loop runner (simeval/app/batched.py) asks a policy at each step whether it `replans_next`; where it does,
the runner builds the ego's Scene (the costly part of a step) and, when the policy has a `predictor`, may predict it
in one batch with other episodes' Scenes and hand `act` that Prediction. Between replans `act` takes a light ego
state instead (simeval/app/policy.py `EgoState`). A policy that never replans (highway-env's own IDM driving the ego,
simeval/app/episodes.py `IdmPolicy`) has no predictor and never needs a Scene.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from simeval.predictor import Prediction, Predictor


@runtime_checkable
class Policy(Protocol):
    """A driver stepped once per simulator step.

    name:         how the policy is called in tables.
    predictor:    what it predicts with at a replanning step (None: it never predicts).
    replans_next: whether the next `act` needs the ego's full Scene (else a light ego state is enough).
    reset():      forget the last episode (called before each episode's first step).
    act(state, prediction=None): the action for this step; `prediction`, at a replanning step, the predictor's
                  for that Scene made beforehand (None: the policy predicts itself, if it predicts at all).
    """

    @property
    def name(self) -> str: ...

    @property
    def predictor(self) -> Predictor | None: ...

    @property
    def replans_next(self) -> bool: ...

    def reset(self) -> None: ...

    def act(self, state: Any, prediction: Prediction | None = None) -> Any: ...
