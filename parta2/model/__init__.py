"""parta2.model"""
