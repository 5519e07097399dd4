"""Decision-making for the unprotected left turn: features, policies, planner and trainer."""
