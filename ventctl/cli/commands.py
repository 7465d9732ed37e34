"""ventctl sub-commands."""
