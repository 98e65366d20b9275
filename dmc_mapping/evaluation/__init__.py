"""The paper's experiments: metrics, sweeps, plots and the HTML report."""
