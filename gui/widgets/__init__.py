"""Small reusable widgets (no panel logic): the cleanup steps' parameter editors."""
