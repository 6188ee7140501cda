"""mav-ssl: onboard vision that lets a small drone find a safe place to land with one downward camera.

Optical-flow surface roughness (Ho et al. 2015) teaches an appearance model online; a second path
classifies the ground per superpixel (Low & Manzanera 2010). See README.md and docs/.
"""
__version__ = "0.1.0"
