"""Worked examples of user systems (issue 12): each module declares a system with casadi,
its ground truth and a certifiable safety law, and is named by scenarios as
``"safemm.examples.<module>:<attribute>"``.

- :mod:`safemm.examples.boat`: a boat crossing a river whose current is unknown (the
  ``boat_ode`` and ``boat`` scenarios; the tutorial ``docs/user_systems.md``).
"""
