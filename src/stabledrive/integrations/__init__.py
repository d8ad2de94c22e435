"""Old import paths kept for users: ``stabledrive.integrations.navsim`` is now
`stabledrive.navsim.agent`."""
