"""The simulator side of the rig: the plant (``plant/``), the emulated PLC and its Modbus/TCP server
(``emulator/``), the network fault proxy and the fault table (``faults.py``) and the one rig builder
(``rig.py``: emulator + port + loop, for ``run --emulator``, the HIL runner, the soak, the timing
benchmark and the tests). The daemon never imports this package (tests/test_architecture.py)."""
