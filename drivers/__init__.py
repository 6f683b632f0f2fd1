"""Hardware I/O for the robot: RPLIDAR S2 (serial), Vicon UDP Object Stream, CAN actuators.

Each driver is a pure codec + a transport + a protocol-exact fake that ships in the package (like
python-can's ``virtual`` bus): :mod:`drivers.rplidar`, :mod:`drivers.vicon`, :mod:`drivers.can`.
This package depends on nothing else of the project (stdlib, numpy, pyserial, python-can, pyyaml;
cantools only for DBC files). See ``docs/drivers.md``.
"""
