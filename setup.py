# Provisional: OPS replaces this with the extension build.
from setuptools import setup, find_packages
setup(name="pdmssd", version="0.1.0", packages=find_packages(include=["pdmssd", "pdmssd.*"]))
