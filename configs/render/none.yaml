# render=none (the default): a run renders nothing at its end.
enabled: false
