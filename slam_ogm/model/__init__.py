"""Forward sensor models as pattern-based ray factors (paper Sec. VI): the models, their energy tables and the per-ray factor kernels every solver shares."""
