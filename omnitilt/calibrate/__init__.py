"""Calibration procedures: ``omnitilt calibrate stereo | hand-eye | probe``.

Each procedure module has ``main(argv) -> int`` (options: :mod:`omnitilt.calibrate._cli`). The maths
(:mod:`._solve`, :mod:`._board`, :mod:`._poses`, :mod:`._se3`) has no I/O; the twin bench
(:mod:`._twin`) drives the simulated twin on its clock; the results are versioned calibration files
(:mod:`bus.calibration`).

Each procedure updates what it measures and keeps the rest of the physical chain: ``stereo`` writes
T_cl_cr (the left camera stays where it was on the probe); ``hand-eye`` writes T_p_cl (from the left
camera on the flange, T_f_cl, and the base calibration's T_f_p); ``probe`` writes the tip point of
T_f_p and re-expresses T_p_cl so that the cameras stay where they are on the flange.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    from omnitilt.dispatch import run

    return run(sys.modules[__name__], "calibrate", argv)
