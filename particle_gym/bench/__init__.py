"""Measurements behind a command line: ``python -m particle_gym.bench --help``.

``accuracy``: the work-precision report of every integrator on the scenes of ``scenes.py``
against ``scipy.integrate.solve_ivp`` (DOP853) references (``reference.py``), written to
docs/accuracy.md and docs/accuracy/*.png (``accuracy.py``). Needs the ``bench`` extra (scipy,
matplotlib).
"""
