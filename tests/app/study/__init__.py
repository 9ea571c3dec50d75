"""Tests of `app.study`."""
