"""Recipes: the library's stages strung into whole experiments (the demo's recipe over routes and seeds).

Above the trainers and the evaluation; it parses no arguments (the command-line modules do).
"""
