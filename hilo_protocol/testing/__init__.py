"""Conformance suites shipped with the package: a lab runs them on its own driver, device
or optimiser, on an installed ``hilo-protocol`` (no repository needed).

Both suites are pytest classes: subclass one in a test file of your own and run pytest on
that file. They need pytest (``pip install "hilo-protocol[conformance]"``); importing this
package does not import pytest, importing a suite's module does.

* :mod:`hilo_protocol.testing.driver` — :class:`~hilo_protocol.testing.driver.DriverConformance`,
  the driver conformance suite (docs/can.md §8): trials, limits, faults and the re-arm,
  the emergency stop, the safe-state contract, and for a subclass that can watch the wire
  what reaches the device after a fault. Subclass it with ``make_driver()``;
  :func:`~hilo_protocol.testing.driver.profile_context` builds a driver's context from a
  device profile::

      # test_our_exo.py — pytest test_our_exo.py
      from hilo_protocol.drivers import create_driver
      from hilo_protocol.testing.can_wire import CanWire
      from hilo_protocol.testing.driver import DriverConformance, profile_context

      class TestOurExo(DriverConformance):
          streaming = True
          stop_within_s = 0.3

          def make_driver(self):
              return create_driver("can", profile_context(
                  "exo_h3", realtime=True, interface="socketcan", channel="can0",
                  limits={"max_torque_nm": 5.0}, simulated_firmware={"enabled": False}))

          def command_monitor(self, driver):  # the wire checks (generic CAN layout)
              return CanWire(driver.context.options)

  :mod:`hilo_protocol.testing.can_wire` — :class:`~hilo_protocol.testing.can_wire.CanWire`,
  a second node on a CAN channel decoding the host's commands from the profile's DBC.

* :mod:`hilo_protocol.testing.optimizer` —
  :class:`~hilo_protocol.testing.optimizer.OptimizerContract`, the ask/tell contract:
  order enforced, bad costs refused without a trace, bounds, same seed → same asks, the
  global random states untouched, snapshots that continue bit for bit (in a fresh process
  too) and damaged ones refused. Subclass it with ``settings``::

      # test_our_settings.py — pytest test_our_settings.py
      from hilo_protocol.optimizer import OptimizerSettings
      from hilo_protocol.testing.optimizer import OptimizerContract

      class TestSurrogate(OptimizerContract):
          settings = OptimizerSettings(name="surrogate")
"""
