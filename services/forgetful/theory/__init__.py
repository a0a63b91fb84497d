"""The paper's Section VI as a tool: exact ridge-regression deletion analysis (:mod:`.ridge`)."""
