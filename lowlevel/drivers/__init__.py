"""Robot-side device drivers and wire codecs for the low-level process.

- :mod:`lowlevel.drivers.cia301` — pure CANopen (CiA 301) frame builders and parsers
  (NMT, SYNC, heartbeat, EMCY, SDO, PDO mapping entries);
- :mod:`lowlevel.drivers.cia402` — the CiA 402 drive-profile state machine (controlword /
  statusword) as pure functions;
- :mod:`lowlevel.drivers.vn100` — the VectorNav VN-100 binary output protocol and a serial reader.

numpy, pyserial, python-can and the standard library only (this runs on the robot's computer).
The simulated bus in ``hil`` reuses these codecs for the drive side.
"""
