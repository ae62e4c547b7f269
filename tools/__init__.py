"""Things a person runs beside the library: benchmarks, the flow visualizer, plots. Nothing imports tools."""
