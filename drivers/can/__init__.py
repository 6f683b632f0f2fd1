"""CAN actuators over python-can: VESC and a configurable generic frame, plus a fake ECU.

* :mod:`.vesc` - VESC codec (SET_RPM / SET_CURRENT / SET_CURRENT_BRAKE / servo / STATUS).
* :mod:`.generic` - the generic int16 steer/throttle + alive counter + CRC8 frame (optional DBC).
* :mod:`.actuator` - :class:`Actuator`, :func:`make_actuator` and the configuration dataclasses.
* :mod:`.fake_ecu` - :class:`FakeEcu`, a controller on a (virtual) bus that decodes the frames (with
  the VESC firmware's min-ERPM brake and timeout brake current), and :class:`FaultyBus`, a wrapper
  that makes sends fail (send errors, bus-off).

The package is named ``drivers.can``; inside it ``import can`` is python-can (absolute imports).
"""

from .actuator import (
    Actuator,
    ActuatorConfig,
    ActuatorHealth,
    ActuatorStats,
    GenericFrameActuator,
    VescActuator,
    VescConfig,
    VescTelemetry,
    make_actuator,
)
from .fake_ecu import EcuState, FakeEcu, FaultyBus
from .generic import GenericFrameConfig

__all__ = [
    "Actuator",
    "ActuatorConfig",
    "ActuatorHealth",
    "ActuatorStats",
    "GenericFrameActuator",
    "GenericFrameConfig",
    "VescActuator",
    "VescConfig",
    "VescTelemetry",
    "make_actuator",
    "EcuState",
    "FakeEcu",
    "FaultyBus",
]
