"""sims: MJX quadcopter model, scenario maps, camera, closed-loop rollouts and missions."""
