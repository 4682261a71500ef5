"""Toy multipoint problems with closed-form optima."""
