"""Identification of a piezo stage for the controller: excite it within safe limits, fit eq. (2)
with Bouc-Wen hysteresis to the sampled response, and write controller parameters that fit it.

Modules of one job each: :mod:`.model` (eq. (2) + Bouc-Wen, sampled), :mod:`.excitation`
(steps, quasi-static loops and a chirp, refused before they start if they could leave the safe
range), :mod:`.fit` (least-squares fit with confidence intervals and a plain statement of what
the data does not determine), :mod:`.tuning` (the bench's gain search run on an identified model),
:mod:`.write` (the controller's parameter YAML), :mod:`.data` (bags in and out) and
:mod:`.plots` (PNG figures). No rclpy and no simulator here: the ROS shell is
``piezo_control.nodes.identify``.
"""
