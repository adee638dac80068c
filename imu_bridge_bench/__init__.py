"""
``make bench``: the bridge measured beside its floors, in one run on this machine.

Run from the repository root (``python -m imu_bridge_bench --help``); it is not installed with
the package. Every figure is printed beside a floor measured in the same run, with the ratio and
the target of issue 5.
"""
