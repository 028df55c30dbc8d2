"""Event-based control units ``A_S`` and ``A_G`` (thesis Fig. 1.5, method.md sections 3-4).

Each unit is a pure, time-explicit step ``step(t, local, inbox) -> StepOutput`` over a
frozen state; the classes hold the state and call the pure functions
(:func:`standon_step`, :func:`giveway_step`), so the lockstep simulator, the bench runtime
and flight all run the very same code.

* :class:`StandOnUnit` follows its desired trajectory ``w_S,d`` (which may change at any
  time: it then replans from its current reference state and may push ``S_S``), and answers
  every request ``R_G`` with ``S_S``: its *reference* position and velocity now plus its
  remaining trajectory. Sending the reference (not the estimate) makes the give-way's set
  grow from the planning limits, with the stand-on's tracking-error bound as the sample's
  position error.
* :class:`GiveWayUnit` wires the delay estimator D, the prediction unit G, the event
  generator E and the planning unit T: it keeps ``P_S`` from the last reply, requests
  data at ``t_k - tau_max``, plans proactive changes against the communicated ``w_S``,
  switches to the verified contingency at ``t_k`` when no data came, and returns to
  ``w_G,d`` when it can.
* Baselines behind the same interface: :class:`PeriodicGiveWayUnit` (requests at a fixed
  rate instead of on events) and :class:`IdealGiveWayUnit` (continuous exact knowledge of
  the stand-on, no radio).

Messages in the outbox are ``onboard.messages`` objects; the shell seals and transports them
(``onboard.radio.RadioCore``). The inbox holds received items with ``.msg`` and
``.t_rx_s`` (``onboard.radio.Received``).

The units live in :mod:`onboard.unit_interfaces`, :mod:`onboard.standon_unit`,
:mod:`onboard.giveway_unit`, :mod:`onboard.baselines`, :mod:`onboard.formation_unit` and
:mod:`onboard.planning_t`; this module re-exports their public names (``__all__``).
"""

from onboard.baselines import (
    IdealGiveWayUnit,
    PeriodicGiveWayUnit,
)
from onboard.formation_unit import (
    FormationConfig,
    FormationGiveWayUnit,
    FormationState,
    _circle_sample,  # noqa: F401 (private, kept at its old path)
    formation_step,
)
from onboard.giveway_unit import (
    DELAY_REFRESH_S,
    RTT_BOUND_FACTOR,
    GiveWayConfig,
    GiveWayState,
    GiveWayUnit,
    giveway_init,
    giveway_step,
)
from onboard.planning_t import (
    SHADOW_MARGIN,
    SHADOW_STEP_S,
    CircularStandOnPlanner,
    PlanningT,
    timed_trajectory,
)
from onboard.standon_unit import (
    MAX_SEGMENTS_SENT,
    StandOnConfig,
    StandOnState,
    StandOnUnit,
    standon_init,
    standon_step,
)
from onboard.unit_interfaces import (
    TAU_CAP_S,
    ChannelDelay,
    ControlUnit,
    DelaySource,
    FixedDelay,
    FixedDelayEstimate,
    GiveWayPlanner,
    LocalState,
    StandOnPlanner,
    StepOutput,
    _tau,  # noqa: F401 (private, kept at its old path for the tests)
    shift_trajectory,
)

__all__ = [
    "ChannelDelay",
    "CircularStandOnPlanner",
    "ControlUnit",
    "DELAY_REFRESH_S",
    "DelaySource",
    "FixedDelay",
    "FixedDelayEstimate",
    "FormationConfig",
    "FormationGiveWayUnit",
    "FormationState",
    "GiveWayConfig",
    "GiveWayPlanner",
    "GiveWayState",
    "GiveWayUnit",
    "IdealGiveWayUnit",
    "LocalState",
    "MAX_SEGMENTS_SENT",
    "PeriodicGiveWayUnit",
    "PlanningT",
    "RTT_BOUND_FACTOR",
    "SHADOW_MARGIN",
    "SHADOW_STEP_S",
    "StandOnConfig",
    "StandOnPlanner",
    "StandOnState",
    "StandOnUnit",
    "StepOutput",
    "TAU_CAP_S",
    "formation_step",
    "giveway_init",
    "giveway_step",
    "shift_trajectory",
    "standon_init",
    "standon_step",
    "timed_trajectory",
]
