"""Decision makers: UGV planners and UAV policies, as pure seeded step(obs) -> cmd objects."""
