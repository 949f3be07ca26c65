"""run room."""
