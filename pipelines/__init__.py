"""One robot's pipeline per sensor kind: frontends + graph + fuser behind one contract."""
