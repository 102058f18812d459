"""The paper's mathematics and ours: pure numpy/scipy, no I/O.

Conventions used throughout this package:

* Local frame centred on the central robot (CR): x = East, y = North, metres.
* Angles (θ, φ, ψ, ξ) in radians, counter-clockwise from East, as in the paper. Bearings (clockwise from
  true North, degrees) exist only in :mod:`aoa_rescue.science.angles`, the one place that converts.
* Measurements are path-length differences in metres: ``delay_m = c · (T_C − T_E)``, the distance by which
  an explorer (ER) is closer to the emitter than the CR. With this sign the paper's eq. 1,
  ``c·τ = L cos(θ − φ0)``, holds with φ0 the direction from the CR *towards* the emitter. (The paper's
  words say ``T_E − T_C``, which would make φ0 the direction the wave travels; we keep its formula and
  state the sign.)
* Noise standard deviations are given as path lengths (``c·σ``) in metres.
"""
