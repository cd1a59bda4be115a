"""Physical models and simulation: subjects, human, exoskeleton, boxes, scenes."""
