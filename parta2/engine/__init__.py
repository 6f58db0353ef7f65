"""parta2.engine"""
