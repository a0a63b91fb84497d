"""The paper's Section VI as a tool: exact ridge-regression deletion analysis (:mod:`.ridge`) and the
supervised exclusion experiment on scikit-learn's digits (:mod:`.digits`)."""
