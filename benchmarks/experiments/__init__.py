"""The thesis experiments at CPU scale, the PEDM baseline, and the quality checks behind the presets."""
