"""Metadata, data files and entry points: setup.cfg (ament_python needs this file)."""
from setuptools import setup

setup()
