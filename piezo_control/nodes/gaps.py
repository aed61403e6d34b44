"""The controller node's sensor-gap handling: hold, then a slew-limited ramp to the safe voltage.

A mixin of ``ControllerNode`` (``piezo_control.nodes.controller``; it holds the state these
methods use: ``ctrl``, ``params``, ``_last_rx_ns``, ``_hold``, ``_safe_state``, ``_thaw``,
``_ramp_v``/``_ramp_t``, the counters and ``pub_voltage``/``_vmsg``). No position for
``sensor_timeout``: hold (the output stays, the law disabled at it: adaptation and integration
frozen). No position for ``safe_timeout``: the output ramps to ``safe_voltage`` at
``safe_ramp_rate``. A good sample after either is computed frozen (``_thaw``), and the node
re-enables the law after it, bumplessly. One log line per safe episode at its start and end.
"""

from __future__ import annotations


class SensorGaps:
    """``_on_watchdog`` (the node's watchdog timer), ``_leave_hold`` (on a good sample)."""

    def _on_watchdog(self) -> None:
        if self._last_rx_ns is None:
            return
        now = self.get_clock().now().nanoseconds
        gap = now - self._last_rx_ns
        if self._safe_state:
            self._ramp(now)   # on to the safe voltage; keeps a (re)started plant there
            return
        if gap > self._safe_timeout_ns:
            self._hold = self._safe_state = True
            self.safe_entries += 1
            self._ramp_v, self._ramp_t = self.ctrl.last_output, now
            self.ctrl.set_enabled(False, self._ramp_v)
            self.get_logger().error(
                f"no position for {gap * 1e-9:.3f} s: safe state {self.safe_entries}, ramping "
                f"from {self._ramp_v:g} V to {self.params['safe_voltage']:g} V at "
                f"{self.params['safe_ramp_rate']:g} V/s, adaptation frozen "
                f"({self.hold_episodes} holds so far)")
            self._ramp(now)
        elif gap > self._sensor_timeout_ns and not self._hold:
            self._hold = True       # the output stays where it is (the plant holds it)
            self.hold_episodes += 1
            self.ctrl.set_enabled(False, self.ctrl.last_output)

    def _ramp(self, now: int) -> None:
        """Safe state: move the output towards safe_voltage at safe_ramp_rate and publish it."""
        target = self.params["safe_voltage"]
        step = self.params["safe_ramp_rate"] * (now - self._ramp_t) * 1e-9
        v = self._ramp_v
        v = min(v + step, target) if v < target else max(v - step, target)
        self._ramp_v, self._ramp_t = v, now
        self.ctrl.set_enabled(False, v)
        self._vmsg.data = v
        self.pub_voltage.publish(self._vmsg)

    def _leave_hold(self, now: int) -> None:
        """A good sample after a gap: it is computed frozen, the law continues after it."""
        gap = (now - self._last_rx_ns) * 1e-9
        if self._safe_state:
            self.get_logger().info(
                f"position samples are back after {gap:.3f} s: leaving safe state "
                f"{self.safe_entries} bumplessly from {self._ramp_v:g} V")
        else:
            self.get_logger().warning(
                f"position gap of {gap * 1e3:.1f} ms: held {self.ctrl.last_output:g} V with "
                f"adaptation frozen (hold {self.hold_episodes})", throttle_duration_sec=1.0)
        self._hold = self._safe_state = False
        self._thaw = True


__all__ = ["SensorGaps"]
