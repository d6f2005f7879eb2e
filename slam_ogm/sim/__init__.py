"""Simulated data: floor-plan worlds (built-in or a Stage bitmap) and a laser simulator driving a robot through them."""
