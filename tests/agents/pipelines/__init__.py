"""Tests of `agents.pipelines`."""
