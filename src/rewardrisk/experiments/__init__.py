"""The experiments layer: TOML configs (bundled ones in configs/), the results store, sweeps,
figures, the HTML report, and `rewardrisk train`'s train + evaluate + files."""
