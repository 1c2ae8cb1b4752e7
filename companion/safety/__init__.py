"""Safety between the controller and the link: the filter every command passes (filter.py)."""
