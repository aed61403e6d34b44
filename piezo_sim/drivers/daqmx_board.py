"""What the stand-in NI-DAQmx (:mod:`piezo_sim.drivers.daqmx_standin`) holds: boards as NI MAX
lists them, joints (a simulated stage wired to an analog input and an analog output), the
faults a test injects, and DAQmx's codes and first lines for the errors it reports. Plain data,
no nidaqmx.
"""

from __future__ import annotations

from dataclasses import dataclass

LATE_CODES = (-209800, -209801, -209802, -209803, 209800, 209801, 209802)
MESSAGES = {       # DAQmx's first lines
    -200220: "Device identifier is invalid.",
    -200170: "Physical channel specified does not exist on this device.",
    -200077: "Requested value is not a supported value for this property. The property value "
             "may be monotonically increasing or decreasing with other values.",
    -200088: "Task specified is invalid or does not exist.",
    -200474: "Wait Until Done did not indicate that the task was done within the specified "
             "timeout.",
    -200846: "Cannot write when auto-start is false and the task is not running.",
    -201003: "Device cannot be accessed. Possible causes: the device is no longer present in "
             "the system, the device is not powered, the device is powered but was "
             "temporarily without power.",
    -209800: "DAQmx Read did not complete before the arrival of the next sample clock.",
    -209801: "DAQmx Write did not complete before the arrival of the next sample clock.",
    -209802: "DAQmx Wait for Next Sample Clock detected one or more missed sample clocks "
             "since the last call to Wait for Next Sample Clock.",
    -209803: "DAQmx Wait for Next Sample Clock detected 3 or more missed sample clocks since "
             "the last call to Wait for Next Sample Clock.",
    209800: "DAQmx Read did not complete before the arrival of the next sample clock.",
    209801: "DAQmx Write did not complete before the arrival of the next sample clock.",
    209802: "DAQmx Wait for Next Sample Clock detected one or more missed sample clocks.",
    # not checked against a board: the wording of DAQmx's name for the code
    -201265: "Overvoltage protection has been activated.",
}
NOT_FOUND = ("Could not find an installation of NI-DAQmx. Please ensure that NI-DAQmx is "
              "installed on this machine or contact National Instruments for support.")


@dataclass
class Board:
    """One device as NI MAX lists it (ranges as DAQmx gives them: low, high, low, high, ...)."""

    name: str = "Dev1"
    product_type: str = "PCIe-6323"
    ai: int = 32
    ao: int = 4
    ai_ranges: tuple = (-10.0, 10.0, -5.0, 5.0, -1.0, 1.0, -0.2, 0.2)
    ao_ranges: tuple = (-10.0, 10.0)
    hwtsp: bool = True
    clock_ppm: float = 0.0        # how much slower its sample clock runs than the loop's clock


#: a USB bench board: on-demand only
USB_6001 = Board("Dev1", "USB-6001", ai=8, ao=2, ai_ranges=(-10.0, 10.0),
                 ao_ranges=(-10.0, 10.0), hwtsp=False)


@dataclass
class Joint:
    """A simulated stage wired to one analog input (its sensor's conditioner) and one analog
    output (its amplifier's input)."""

    stage: object = None                  # a piezo_sim Stage; None: 0 V in, writes dropped
    ai: str = "Dev1/ai0"
    ao: str = "Dev1/ao0"
    sensor_gain: float = 4.5e-6           # m per V of the conditioner's output
    sensor_offset: float = 0.0            # m at 0 V
    amplifier_gain: float = 12.0          # stage V per V of the amplifier's input
    clocked: object = None                # the stage on its grid, from the first start


@dataclass
class Fault:
    """The ``at``-th call (from 0) of ``call`` and the ``count - 1`` after it (None: every one
    from then on) report ``code``; as a warning where ``warning``; naming the physical channel
    ``channel`` where given (DAQmx's extended text: ``Channel Name: Dev1/ai1``)."""

    call: str
    code: int
    at: int = 0
    count: int | None = 1
    warning: bool = False
    channel: str = ""


__all__ = ["Board", "Fault", "Joint", "LATE_CODES", "MESSAGES", "NOT_FOUND", "USB_6001"]
