// One avatar per person on a version-2 stream (?v=2): enter binds an avatar, poses drive it, leave frees it.
using System;
using System.Collections.Generic;

namespace Movin.Client.Core
{
    /// What MovinPeople drives: one avatar, bound to one person id at a time.
    public interface IMovinPersonAvatar
    {
        /// The avatar now shows person `person`, whose bone offsets (J, metres, stream frame) are `offsets`.
        void Bind(uint person, Vec3[] offsets);
        /// One pose of the bound person (stream frame; MovinCoordinates.ToUnity converts).
        void Apply(MovinPose pose);
        /// The person left (or the stream restarted): the avatar is free again.
        void Release();
    }

    /// Assigns avatars to the people of one stream: from `avatars` in their order (the first free
    /// one), then from `spawn` (null: no more avatars; a person without one is counted in
    /// Unassigned). A version-1 stream's poses (Person 0) drive one avatar as person 0.
    public sealed class MovinPeople
    {
        readonly List<IMovinPersonAvatar> _avatars;
        readonly Func<uint, IMovinPersonAvatar> _spawn;
        readonly Dictionary<uint, IMovinPersonAvatar> _bound = new Dictionary<uint, IMovinPersonAvatar>();
        readonly HashSet<uint> _unassigned = new HashSet<uint>();

        public MovinPeople(IEnumerable<IMovinPersonAvatar> avatars, Func<uint, IMovinPersonAvatar> spawn = null)
        {
            _avatars = new List<IMovinPersonAvatar>(avatars ?? new IMovinPersonAvatar[0]);
            _spawn = spawn;
        }

        public MovinSkeleton Skeleton { get; private set; }
        /// People in view who have no avatar (the list ran out and nothing spawns).
        public int Unassigned { get { return _unassigned.Count; } }
        /// The ids with an avatar, ascending.
        public List<uint> People { get { var ids = new List<uint>(_bound.Keys); ids.Sort(); return ids; } }

        /// The avatar bound to `person`, or null.
        public IMovinPersonAvatar AvatarOf(uint person)
        {
            IMovinPersonAvatar avatar;
            return _bound.TryGetValue(person, out avatar) ? avatar : null;
        }

        /// Takes one decoded message; true when it changed or drove an avatar.
        public bool Handle(MovinMessage m)
        {
            switch (m.Kind)
            {
                case MovinMessageKind.Skeleton:
                    ReleaseAll();
                    Skeleton = m.Skeleton;
                    return true;
                case MovinMessageKind.Enter:
                    return Bind(m.Event.Person, m.Event.Offsets) != null;
                case MovinMessageKind.Leave:
                    _unassigned.Remove(m.Event.Person);
                    IMovinPersonAvatar avatar;
                    if (!_bound.TryGetValue(m.Event.Person, out avatar)) return false;
                    _bound.Remove(m.Event.Person);
                    avatar.Release();
                    return true;
                case MovinMessageKind.Pose:
                    if (Skeleton == null || m.Pose.JointCount != Skeleton.JointCount) return false;
                    var target = AvatarOf(m.Pose.Person) ?? Bind(m.Pose.Person, m.Pose.Offsets);
                    if (target == null) return false;
                    target.Apply(m.Pose);
                    return true;
                default:
                    return false;
            }
        }

        /// Frees every avatar (a new skeleton message: the server restarted the stream).
        public void ReleaseAll()
        {
            foreach (var avatar in _bound.Values) avatar.Release();
            _bound.Clear();
            _unassigned.Clear();
        }

        IMovinPersonAvatar Bind(uint person, Vec3[] offsets)
        {
            var avatar = AvatarOf(person);
            if (avatar != null) return avatar;
            var taken = new HashSet<IMovinPersonAvatar>(_bound.Values);
            foreach (var candidate in _avatars)
                if (!taken.Contains(candidate)) { avatar = candidate; break; }
            if (avatar == null && _spawn != null)
            {
                avatar = _spawn(person);
                if (avatar != null) _avatars.Add(avatar);
            }
            if (avatar == null)
            {
                _unassigned.Add(person);
                return null;
            }
            _unassigned.Remove(person);
            _bound[person] = avatar;
            avatar.Bind(person, offsets);
            return avatar;
        }
    }
}
