"""insreplay synthesizer: simulated VN-100 flights with truth."""
