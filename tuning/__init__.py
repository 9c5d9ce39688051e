"""tuning: vmapped sweeps, Taguchi designs and gradient tuning of the user parameters."""
