"""The compute layer, below training and evaluation: the CPU split into JAX devices and runs
spread over them (`devices`), and lowered programs kept on disk (`programs`)."""

from rewardrisk.compute.devices import available_cores, use_cpu_devices

__all__ = ["available_cores", "use_cpu_devices"]
