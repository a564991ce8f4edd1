"""Controller plugin interface.

A controller plugin is a class registered under ``hccbench.controllers``. The harness constructs it with
its settings, calls :meth:`Controller.prepare` once per comparison (robot, task stack, horizon, noise), and
runs the returned :class:`Policy` on the nonlinear plant for every Monte-Carlo sample (batched, common
random numbers). Controllers that solve SDPs declare ``uses_sdp = True`` and receive an SDP back-end.

Settings are typed: a plugin declares ``settings_type``, a frozen dataclass of :func:`hccbench.settings.option`
fields; the constructor validates its keyword arguments into ``self.config`` once (one-line errors naming the
key, the bad value and the valid ones) and :meth:`Controller.validate_settings` does the same for a mapping
(e.g. the command line's ``--set CONTROLLER.KEY=VALUE``, whose values may be strings).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from hccbench.hcc.model import TaskPrediction
from hccbench.hcc.report import SolveReport
from hccbench.settings import declared, validate
from hccbench.sim import BatchPolicy

__all__ = ["Controller", "Policy", "TaskPrediction"]

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario


@dataclass
class Policy:
    """What :meth:`Controller.prepare` returns.

    Attributes:
        policy: Batch policy run by the simulator.
        status: ``"ok"`` or a failure status (e.g. ``"infeasible"``, ``"numerical_error"``); a policy whose
            status is not ``"ok"`` is not simulated, and the cell is recorded with that status.
        predictions: Linear-model predictions per task name (HCC variants), else empty.
        info: JSON-ready diagnostics stored with the cell: for HCC controllers exactly ``report.to_json()``, for
            the baselines their counters (HQP: QP failures, updated during the rollout).
        message: One line on a failure or a note.
        report: The typed solve report of an HCC controller (:class:`hccbench.hcc.report.SolveReport`), None for
            the baselines.
    """

    policy: BatchPolicy | None
    status: str = "ok"
    predictions: dict[str, TaskPrediction] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    message: str = ""
    report: SolveReport | None = None

    def __post_init__(self) -> None:
        if self.report is not None and not self.info:
            self.info = self.report.to_json()


class Controller(abc.ABC):
    """Base class of controller plugins.

    Class attributes:
        name: Registry name.
        description: One line for ``hccbench list controllers``.
        uses_sdp: Whether :meth:`prepare` needs an SDP back-end (``--solver`` multiplies these only).
        settings_type: The frozen settings dataclass (:mod:`hccbench.settings`); None (a plugin that declares
            none) accepts any settings unchecked.
        SETTINGS: The declared setting names (derived from ``settings_type``).

    Attributes:
        settings: The settings as given (a mapping; labels and content hashes use it).
        config: The validated settings (an instance of ``settings_type``; None without one).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    uses_sdp: ClassVar[bool] = False
    settings_type: ClassVar[type | None] = None
    SETTINGS: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.settings_type is not None:
            cls.SETTINGS = declared(cls.settings_type)

    def __init__(self, **settings: Any):
        self.config = self.validate_settings(settings)
        self.settings = dict(settings)

    @classmethod
    def validate_settings(cls, values: Mapping[str, Any]) -> Any:
        """``values`` validated into :attr:`settings_type` (one-line :class:`~hccbench.errors.UsageError` if bad)."""
        if cls.settings_type is None:
            return None
        return validate(cls.settings_type, values, cls.name)

    @abc.abstractmethod
    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Build the policy for one scenario.

        Args:
            scenario: Robot, plant, task stack, spline references and the noise-free reference rollout.
            solver: SDP back-end (controllers with ``uses_sdp``), else None.

        Returns:
            The policy with its status, predictions and diagnostics. Failures (infeasible SDPs, solver
            errors) are returned as a status, never raised.
        """
