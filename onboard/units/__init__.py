"""The control units of the thesis' Fig. 1.5 (pure core).

The give-way unit's four parts: the delay estimator D (``delay``, over the Rice/Gilbert-Elliott
``channel_model`` and its ``channel_params``), the prediction unit G (``prediction``), the event
generator E (``events``) and the planning unit T (``planning_unit``, over ``onboard.planning``).
The units built from them: ``standon`` (A_S), ``giveway`` (A_G), ``formation``, the
``baselines``; their step protocol in ``interfaces``; ``build`` makes both from a scenario.
"""
