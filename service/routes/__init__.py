"""Thin HTTP routes: parse, call ``service.jobs``, answer."""
